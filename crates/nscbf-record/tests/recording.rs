//! Writes recordings through the public API and reads them back with the independent `mcap` reader.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};

use foxglove::messages::{JointState, JointStates};
use foxglove::messages::{FrameTransforms, Log, SceneUpdate};
use foxglove::Decode;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use nscbf_record::{
    round_mantissa, DRAWN_MANTISSA_BITS,
    barrier_color, seconds_to_nanos, CapsuleVisual, Clearance, FramePose, LogLevel,
    Metadata, RecordError, RecordOptions, Recorder, SceneState, Sphere,
};

fn temp_path(tag: &str) -> PathBuf {
    static N: AtomicUsize = AtomicUsize::new(0);
    let n = N.fetch_add(1, Ordering::Relaxed);
    std::env::temp_dir().join(format!(
        "nscbf-record-{}-{tag}-{n}.mcap",
        std::process::id()
    ))
}

fn metadata() -> Metadata {
    let mut m = Metadata::new();
    let scenario = m.entry("scenario".into()).or_default();
    scenario.insert("name".into(), "unit".into());
    scenario.insert("toml".into(), "[robot]\nduration = 1.0\n".into());
    scenario.insert("seed".into(), "42".into());
    m.entry("versions".into())
        .or_default()
        .insert("nscbf".into(), "0.1.0".into());
    m
}

const FRAMES: [&str; 3] = ["panda_link0", "panda_link1", "panda_link2"];

fn pose(t: f64, k: usize) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(0.1 * k as f64, t, -t),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), t + k as f64),
    )
}

struct Written {
    path: PathBuf,
    ticks: usize,
}

/// A 1 kHz episode of `ticks` ticks with /tf and /scene every 10th tick and a log line every 100th.
fn write_episode(ticks: usize) -> Result<Written, RecordError> {
    let path = temp_path("episode");
    let mut rec = Recorder::create(&path, &metadata())?;
    rec.set_capsules(&[CapsuleVisual {
        name: "link1".into(),
        frame: "panda_link1".into(),
        a: Vector3::new(0.0, 0.0, -0.1),
        b: Vector3::new(0.0, 0.0, 0.1),
        radius: 0.07,
    }])?;
    rec.log_static_scene(0.0, &[], &[])?; // the capsule, once
    let joint_states = rec.add_channel::<JointStates>("/joint_states")?;
    rec.register_json(
        "/truth",
        "nscbf.Truth",
        r#"{"type":"object","properties":{"h":{"type":"number"}}}"#,
    )?;
    let names: Vec<String> = (1..=2).map(|i| format!("panda_joint{i}")).collect();
    for i in 0..ticks {
        let t = i as f64 * 1e-3;
        let joints = names
            .iter()
            .zip([t, -t])
            .map(|(name, q)| JointState {
                name: name.clone(),
                position: Some(q),
                velocity: Some(1.0),
                acceleration: None,
                effort: Some(0.25),
            })
            .collect();
        rec.log_message(
            &joint_states,
            t,
            &JointStates {
                timestamp: None,
                joints,
            },
        )?;
        rec.log_json("/truth", t, &format!(r#"{{"h": {}}}"#, 0.5 - t))?;
        if i % 10 == 0 {
            let world = Isometry3::identity();
            let frames = std::iter::once(FramePose {
                parent: "world",
                child: FRAMES[0],
                pose: world,
            })
            .chain((1..FRAMES.len()).map(|k| FramePose {
                parent: FRAMES[k - 1],
                child: FRAMES[k],
                pose: pose(t, k),
            }));
            rec.log_transforms(t, frames)?;
            let reference = Isometry3::translation(0.5, 0.0, 0.4);
            // The number of obstacles varies, to exercise the reused buffers shrinking and growing.
            let obstacles = [Sphere {
                center: Vector3::new(0.6, 0.2, 0.5),
                radius: 0.1,
            }; 2];
            let clearances = [
                Clearance {
                    from: Vector3::new(0.6, 0.2, 0.5),
                    to: Vector3::new(0.1, 0.0, 0.3),
                    h: -0.1,
                },
                Clearance {
                    from: Vector3::new(0.6, 0.2, 0.5),
                    to: Vector3::new(0.2, 0.0, 0.3),
                    h: 2.0,
                },
            ];
            let k = 1 + (i / 10) % 2;
            rec.log_scene(
                t,
                &SceneState {
                    obstacles: &obstacles[..k],
                    obstacle_capsules: &[],
                    reference: Some(&reference),
                    clearances: &clearances[..k],
                },
            )?;
        }
        if i % 100 == 0 {
            rec.log(t, LogLevel::Warning, "nscbf.test", &format!("tick {i}"))?;
        }
    }
    rec.finish()?;
    Ok(Written { path, ticks })
}

fn read(path: &PathBuf) -> Vec<u8> {
    std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn channels_schemas_counts_times_and_metadata_round_trip() -> Result<(), Box<dyn std::error::Error>>
{
    let w = write_episode(1000)?;
    let buf = read(&w.path);

    let mut by_topic: HashMap<String, Vec<mcap::Message<'static>>> = HashMap::new();
    for m in mcap::MessageStream::new(&buf)? {
        let m = m?;
        by_topic.entry(m.channel.topic.clone()).or_default().push(m);
    }
    let count = |t: &str| by_topic.get(t).map_or(0, Vec::len);
    assert_eq!(count("/joint_states"), w.ticks);
    assert_eq!(count("/truth"), w.ticks);
    assert_eq!(count("/tf"), w.ticks / 10);
    assert_eq!(count("/scene"), w.ticks / 10);
    assert_eq!(count("/log"), w.ticks / 100);
    assert_eq!(count("/models"), 1);
    assert_eq!(by_topic.len(), 6);

    let expect = [
        ("/tf", "protobuf", "foxglove.FrameTransforms", "protobuf"),
        ("/scene", "protobuf", "foxglove.SceneUpdate", "protobuf"),
        ("/log", "protobuf", "foxglove.Log", "protobuf"),
        ("/joint_states", "protobuf", "foxglove.JointStates", "protobuf"),
        ("/truth", "json", "nscbf.Truth", "jsonschema"),
    ];
    for (topic, encoding, schema_name, schema_encoding) in expect {
        let ch = &by_topic[topic][0].channel;
        assert_eq!(ch.message_encoding, encoding, "{topic}");
        let schema = ch.schema.as_ref().ok_or("no schema")?;
        assert_eq!(
            (schema.name.as_str(), schema.encoding.as_str()),
            (schema_name, schema_encoding),
            "{topic}"
        );
    }
    // Times: log time = publish time = the simulation time given, per message, in order.
    for (i, m) in by_topic["/joint_states"].iter().enumerate() {
        let ns = seconds_to_nanos(i as f64 * 1e-3).ok_or("time")?;
        assert_eq!((m.log_time, m.publish_time), (ns, ns));
        assert_eq!(ns, i as u64 * 1_000_000);
        let js = JointStates::decode(&m.data[..])?;
        let names: Vec<&str> = js.joints.iter().map(|j| j.name.as_str()).collect();
        assert_eq!(names, ["panda_joint1", "panda_joint2"]);
        assert_eq!(js.joints[0].position, Some(i as f64 * 1e-3), "doubles exact");
        assert_eq!(js.joints[1].effort, Some(0.25));
    }

    // /tf: decoded frames, poses and message timestamps.
    for (j, m) in by_topic["/tf"].iter().enumerate() {
        let t = (10 * j) as f64 * 1e-3;
        let tf = FrameTransforms::decode(&m.data[..])?;
        let pairs: Vec<(&str, &str)> = tf
            .transforms
            .iter()
            .map(|x| (x.parent_frame_id.as_str(), x.child_frame_id.as_str()))
            .collect();
        assert_eq!(
            pairs,
            [
                ("world", "panda_link0"),
                ("panda_link0", "panda_link1"),
                ("panda_link1", "panda_link2")
            ]
        );
        for (k, x) in tf.transforms.iter().enumerate().skip(1) {
            let ts = x.timestamp.ok_or("no stamp")?;
            assert_eq!(ts.total_nanos(), m.log_time);
            let (p, q) = (x.translation.ok_or("tr")?, x.rotation.ok_or("rot")?);
            let want = pose(t, k);
            // Drawn only: the poses rounded to DRAWN_MANTISSA_BITS, nothing else lost.
            let single = |v: f64| f64::from(round_mantissa(v as f32, DRAWN_MANTISSA_BITS));
            let (w, r) = (want.translation.vector, want.rotation);
            assert_eq!([p.x, p.y, p.z], [w.x, w.y, w.z].map(single));
            assert_eq!([q.x, q.y, q.z, q.w], [r.i, r.j, r.k, r.w].map(single));
        }
    }

    // /models: the capsule, once, fixed in its link frame.
    let models = SceneUpdate::decode(&by_topic["/models"][0].data[..])?;
    let capsule = models.entities.first().ok_or("no capsule entity")?;
    assert_eq!(
        (capsule.id.as_str(), capsule.frame_id.as_str(), capsule.frame_locked),
        ("capsule/link1", "panda_link1", true)
    );
    assert_eq!((capsule.cylinders.len(), capsule.spheres.len()), (1, 2));

    // /scene: stable entity ids, one sphere per obstacle, lines coloured by h.
    for (j, m) in by_topic["/scene"].iter().enumerate() {
        let s = SceneUpdate::decode(&m.data[..])?;
        let ids: Vec<&str> = s.entities.iter().map(|e| e.id.as_str()).collect();
        assert_eq!(ids, ["obstacles", "reference", "clearances"]);
        for e in &s.entities {
            assert_eq!(e.timestamp.ok_or("stamp")?.total_nanos(), m.log_time);
        }
        let k = 1 + j % 2;
        assert_eq!(s.entities[0].spheres.len(), k);
        assert_eq!(
            (s.entities[1].arrows.len(), s.entities[1].spheres.len()),
            (3, 1)
        );
        let line = &s.entities[2].lines[0];
        assert_eq!((line.points.len(), line.colors.len()), (2 * k, 2 * k));
        for (c, h) in line.colors.iter().zip([-0.1, -0.1, 2.0, 2.0]) {
            let want = barrier_color(h, RecordOptions::default().h_green);
            let drawn = |v: f64| f64::from(round_mantissa(v as f32, DRAWN_MANTISSA_BITS));
            assert_eq!([c.r, c.g, c.b, c.a], want.map(drawn));
        }
        // The reference triad's arrows point along the world x, y, z axes (identity reference).
        for (a, axis) in s.entities[1]
            .arrows
            .iter()
            .zip([Vector3::x(), Vector3::y(), Vector3::z()])
        {
            let q = a.pose.ok_or("pose")?.orientation.ok_or("q")?;
            let r = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z));
            assert!((r * Vector3::x() - axis).norm() < 1e-12);
        }
    }

    let logs: Vec<Log> = by_topic["/log"]
        .iter()
        .map(|m| Log::decode(&m.data[..]))
        .collect::<Result<_, _>>()?;
    assert_eq!(logs[3].message, "tick 300");
    assert_eq!(
        (logs[3].name.as_str(), logs[3].level),
        ("nscbf.test", foxglove::messages::log::Level::Warning as i32)
    );
    assert_eq!(logs[3].timestamp.ok_or("stamp")?.total_nanos(), 300_000_000);

    // Metadata records, through the summary's index.
    let summary = mcap::Summary::read(&buf)?.ok_or("no summary")?;
    let mut meta: BTreeMap<String, BTreeMap<String, String>> = BTreeMap::new();
    for idx in &summary.metadata_indexes {
        let m = mcap::read::metadata(&buf, idx)?;
        meta.insert(m.name, m.metadata);
    }
    assert_eq!(meta, metadata());
    let stats = summary.stats.ok_or("no statistics")?;
    assert_eq!(
        stats.message_count as usize,
        2 * w.ticks + 2 * w.ticks / 10 + w.ticks / 100 + 1 // + /models
    );
    assert_eq!(
        (stats.message_start_time, stats.message_end_time),
        (0, 999_000_000)
    );
    std::fs::remove_file(&w.path)?;
    Ok(())
}

/// Reads messages linearly until the file ends or breaks; returns them and whether it ended cleanly.
fn linear_scan(buf: &[u8]) -> (Vec<mcap::Message<'static>>, bool) {
    let mut out = Vec::new();
    let Ok(stream) = mcap::MessageStream::new(buf) else {
        return (out, false);
    };
    for m in stream {
        match m {
            Ok(m) => out.push(m),
            Err(_) => return (out, false),
        }
    }
    (out, true)
}

/// Writes `total` small JSON messages, flushing after `flush_after` of them, then dies without a destructor.
fn killed_run(
    tag: &str,
    chunk_size: u64,
    flush_period_s: f64,
    flush_after: Option<usize>,
    total: usize,
) -> Result<Vec<u8>, Box<dyn std::error::Error>> {
    let path = temp_path(tag);
    let options = RecordOptions {
        chunk_size,
        flush_period_s,
        ..RecordOptions::default()
    };
    let mut rec = Recorder::create_with_options(&path, &metadata(), options)?;
    rec.register_json("/truth", "nscbf.Truth", r#"{"type":"object"}"#)?;
    for i in 0..total {
        rec.log_json(
            "/truth",
            i as f64 * 1e-3,
            &format!(r#"{{"i": {i}, "pad": "{}"}}"#, "x".repeat(40)),
        )?;
        if Some(i + 1) == flush_after {
            rec.flush()?;
        }
    }
    // A kill: no destructor runs, nothing the process still holds reaches the file.
    std::mem::forget(rec);
    let buf = read(&path);
    std::fs::remove_file(&path)?;
    Ok(buf)
}

fn recovered(buf: &[u8]) -> Result<usize, Box<dyn std::error::Error>> {
    assert!(
        !matches!(mcap::Summary::read(buf), Ok(Some(_))),
        "a killed file has no summary"
    );
    let (messages, clean) = linear_scan(buf);
    assert!(!clean, "a file without footer cannot end cleanly");
    for (i, m) in messages.iter().enumerate() {
        let v: serde_json::Value = serde_json::from_slice(&m.data)?;
        assert_eq!(v["i"].as_u64(), Some(i as u64), "a prefix, in order");
        assert_eq!(m.log_time, i as u64 * 1_000_000);
    }
    Ok(messages.len())
}

#[test]
fn a_killed_recorder_leaves_exactly_the_flushed_messages_when_the_chunk_is_large(
) -> Result<(), Box<dyn std::error::Error>> {
    // 1 MiB chunks never fill here: only the flush puts messages in the file.
    let buf = killed_run("killed-flush", 1 << 20, NO_TIMED_FLUSH, Some(500), 800)?;
    assert_eq!(recovered(&buf)?, 500);
    let buf = killed_run("killed-noflush", 1 << 20, NO_TIMED_FLUSH, None, 800)?;
    assert_eq!(recovered(&buf)?, 0);
    Ok(())
}

/// A flush period longer than any test episode: only chunk size and explicit flushes count.
const NO_TIMED_FLUSH: f64 = 1e6;

#[test]
fn a_killed_recorder_loses_at_most_the_flush_period_of_simulated_time(
) -> Result<(), Box<dyn std::error::Error>> {
    // Messages 1 ms apart, 1 MiB chunks that never fill: only the 100 ms flush period writes them out.
    // Dying after t = 0.799 s leaves every message before t = 0.7 s (flushed when the one at 0.7 came).
    let buf = killed_run("killed-timed", 1 << 20, 0.1, None, 800)?;
    assert_eq!(recovered(&buf)?, 700);
    Ok(())
}

#[test]
fn a_killed_recorder_loses_at_most_the_open_chunk() -> Result<(), Box<dyn std::error::Error>> {
    // A message is ~80 bytes of record; a 4 KiB chunk closes after ~50 of them.
    let (chunk, total) = (4096, 800);
    let buf = killed_run("killed-chunks", chunk, NO_TIMED_FLUSH, None, total)?;
    let n = recovered(&buf)?;
    assert!(
        n < total && total - n <= chunk as usize / 60,
        "recovered {n} of {total}"
    );
    Ok(())
}

#[test]
fn two_recorders_in_one_process_keep_their_own_messages() -> Result<(), Box<dyn std::error::Error>>
{
    let (pa, pb) = (temp_path("a"), temp_path("b"));
    let mut a = Recorder::create(&pa, &Metadata::new())?;
    let mut b = Recorder::create(&pb, &Metadata::new())?;
    a.register_json("/x", "X", "{}")?;
    b.register_json("/x", "X", "{}")?;
    for i in 0..10 {
        a.log_json("/x", i as f64, r#""a""#)?;
        b.log_json("/x", i as f64, r#""b""#)?;
        b.log(i as f64, LogLevel::Info, "b", "only in b")?;
    }
    a.finish()?;
    drop(b); // Drop finishes too.
    for (p, tag, n) in [(&pa, "a", 10), (&pb, "b", 20)] {
        let buf = read(p);
        let (messages, clean) = linear_scan(&buf);
        assert!(clean);
        assert_eq!(messages.len(), n);
        let json: Vec<_> = messages
            .iter()
            .filter(|m| m.channel.topic == "/x")
            .collect();
        assert!(json
            .iter()
            .all(|m| m.data.as_ref() == format!("\"{tag}\"").as_bytes()));
        std::fs::remove_file(p)?;
    }
    Ok(())
}

#[test]
fn errors_name_the_file_and_the_topic() -> Result<(), Box<dyn std::error::Error>> {
    let path = temp_path("errors");
    let mut rec = Recorder::create(&path, &Metadata::new())?;
    let shown = path.display().to_string();
    rec.register_json("/x", "X", "{}")?;

    let e = rec
        .register_json("/x", "X", "{}")
        .err()
        .ok_or("duplicate accepted")?;
    assert!(matches!(e, RecordError::DuplicateTopic { .. }) && e.to_string().contains("/x"));
    assert!(matches!(
        rec.register_json("/tf", "X", "{}"),
        Err(RecordError::DuplicateTopic { .. })
    ));
    let e = rec
        .register_json("/y", "Y", "{not json")
        .err()
        .ok_or("bad schema accepted")?;
    assert!(matches!(e, RecordError::Json { what: "schema", .. }) && e.to_string().contains("/y"));
    let e = rec
        .log_json("/nope", 0.0, "{}")
        .err()
        .ok_or("unknown topic accepted")?;
    assert!(matches!(e, RecordError::UnknownTopic { .. }) && e.to_string().contains("/nope"));
    let e = rec
        .log_json("/x", 0.0, "{\"a\": ")
        .err()
        .ok_or("bad json accepted")?;
    assert!(matches!(
        e,
        RecordError::Json {
            what: "message",
            ..
        }
    ));
    for t in [f64::NAN, -1e-3, f64::INFINITY, 5e9] {
        let e = rec
            .log_json("/x", t, "{}")
            .err()
            .ok_or("bad time accepted")?;
        assert!(
            matches!(e, RecordError::InvalidTime { .. }) && e.to_string().contains(&shown),
            "{e}"
        );
    }
    let bad = Isometry3::translation(f64::NAN, 0.0, 0.0);
    let e = rec
        .log_transforms(
            0.0,
            [FramePose {
                parent: "world",
                child: "panda_link0",
                pose: bad,
            }],
        )
        .err()
        .ok_or("NaN accepted")?;
    assert!(e.to_string().contains("panda_link0"), "{e}");
    let nan_sphere = [Sphere {
        center: Vector3::new(0.0, f64::NAN, 0.0),
        radius: 0.1,
    }];
    let e = rec
        .log_scene(
            0.0,
            &SceneState {
                obstacles: &nan_sphere,
                ..SceneState::default()
            },
        )
        .err()
        .ok_or("NaN accepted")?;
    assert!(matches!(e, RecordError::NonFinite { .. }));
    assert!(matches!(
        "verbose".parse::<LogLevel>(),
        Err(RecordError::UnknownLevel { .. })
    ));
    assert_eq!("warning".parse::<LogLevel>()?, LogLevel::Warning);
    rec.finish()?;
    // None of the rejected messages reached the file.
    let (messages, clean) = linear_scan(&read(&path));
    assert!(clean && messages.is_empty());
    std::fs::remove_file(&path)?;

    let missing = std::env::temp_dir()
        .join("nscbf-no-such-dir")
        .join("x.mcap");
    let e = Recorder::create(&missing, &Metadata::new())
        .err()
        .ok_or("created in a missing dir")?;
    assert!(matches!(e, RecordError::Create { .. }) && e.to_string().contains("nscbf-no-such-dir"));
    let bad = RecordOptions {
        h_green: 0.0,
        ..RecordOptions::default()
    };
    assert!(matches!(
        Recorder::create_with_options(temp_path("opt"), &Metadata::new(), bad),
        Err(RecordError::InvalidOptions { .. })
    ));
    Ok(())
}

#[test]
fn a_full_disk_is_reported_at_once_not_swallowed() -> Result<(), Box<dyn std::error::Error>> {
    let dev_full = PathBuf::from("/dev/full");
    if !dev_full.exists() {
        return Err("/dev/full missing: this test needs Linux".into());
    }
    // The header is written out in create(), so the failure shows there.
    let e = Recorder::create(&dev_full, &Metadata::new())
        .err()
        .ok_or("write to /dev/full succeeded")?;
    assert!(
        matches!(e, RecordError::Write { .. }) && e.to_string().contains("/dev/full"),
        "{e}"
    );
    Ok(())
}
