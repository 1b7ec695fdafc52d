//! nscbf-record: one episode to one MCAP file, written through the Foxglove SDK.
//!
//! [`Recorder`] is the file: `/tf` (`foxglove.FrameTransforms`), `/scene` (`foxglove.SceneUpdate`), `/log`
//! (`foxglove.Log`), typed protobuf channels ([`Recorder::add_channel`]), JSON channels
//! ([`Recorder::register_json`]), metadata and attachments. [`EpisodeRecorder`] adds the nscbf channels
//! (`/joint_states`, `/controller`, `/safety`, `/truth`, messages generated from `proto/nscbf/*.proto`)
//! and turns a [`nscbf_control::Controller`]'s tick into all of them. Every time is simulation time in
//! seconds; it becomes both the MCAP log (and publish) time and the message's own timestamp, in
//! nanoseconds.
//!
//! A killed process leaves a file without summary and footer. Chunks are small (closed whenever they span
//! [`RecordOptions::flush_period_s`] = 100 ms of simulated time, or reach 1 MiB uncompressed),
//! and each is written whole to the file as soon as it is complete (nothing is held in a buffer of the
//! process), so a linear-scan reader recovers every message but those of the chunk being filled.
//!
//! Inside a chunk the messages are grouped by channel (each channel's in time order): the recorder keeps
//! the open chunk's messages, encoded, per channel and hands them to the MCAP writer channel by channel
//! when the chunk closes. zstd compresses a channel's run of alike messages better than the ticks'
//! interleaving of unlike ones (docs/recording.md, Size); MCAP allows any order within a chunk, and the
//! per-channel message indexes give readers the time order. The live view gets every message at once.
//!
//! ```no_run
//! use nscbf_record::{LogLevel, Metadata, Recorder};
//! let mut metadata = Metadata::new();
//! metadata.entry("scenario".into()).or_default().insert("seed".into(), "7".into());
//! let mut rec = Recorder::create("episode.mcap", &metadata)?;
//! rec.register_json("/truth", "nscbf.Truth", r#"{"type": "object"}"#)?;
//! rec.log_json("/truth", 0.001, r#"{"h_min": 0.3}"#)?;
//! rec.log(0.001, LogLevel::Info, "nscbf", "episode started")?;
//! rec.finish()?;
//! # Ok::<(), nscbf_record::RecordError>(())
//! ```

mod episode;
mod error;
pub mod proto;
mod scene;
mod sink;
pub mod stepper;
pub mod truth;
mod telemetry;

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap, HashSet};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::Arc;

use foxglove::messages::{
    FrameTransform, FrameTransforms, Log, SceneUpdate, Timestamp, Vector3 as FgVector3,
};
use foxglove::{
    Channel, Context, Encode, McapAttachment, McapCompression, McapWriteOptions, McapWriterHandle,
    PartialMetadata, RawChannel, Schema,
};
use nalgebra::Isometry3;
use serde::Serialize;

pub use episode::{EpisodeRecorder, CONTROLLER_TOPIC, JOINT_STATES_TOPIC, SAFETY_TOPIC, TRUTH_TOPIC};
pub use error::RecordError;
pub use telemetry::{plot_f32, round_mantissa, TruthSample, PLOT_MANTISSA_BITS};
pub use scene::{
    barrier_color, BoxVisual, CapsuleVisual, Clearance, ModelVisual, ObstacleCapsule, SceneState, Sphere,
    DRAWN_MANTISSA_BITS, WORLD_FRAME,
};
use scene::{drawn, first_non_finite, quaternion, static_scene, SceneMessage};
use sink::SharedFile;

/// MCAP metadata records: record name -> key/value map (e.g. "scenario" -> {file, name, toml, seed}).
pub type Metadata = BTreeMap<String, BTreeMap<String, String>>;

/// Topic of the frame transforms.
pub const TF_TOPIC: &str = "/tf";
/// Topic of the 3D scene.
pub const SCENE_TOPIC: &str = "/scene";
/// Topic of the static scene (robot meshes, table, boxes), written once.
pub const MODELS_TOPIC: &str = "/models";
/// Topic of the log entries.
pub const LOG_TOPIC: &str = "/log";

/// Chunk compression.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compression {
    /// Zstandard (the default): best ratio.
    Zstd,
    /// LZ4: faster, larger.
    Lz4,
    /// No compression.
    None,
}

/// How the file is written. `RecordOptions::default()` suits a 1 kHz episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecordOptions {
    /// Largest uncompressed chunk (bytes, > 0). A killed run loses at most the chunk being filled. The
    /// default is a cap that a 1 kHz episode does not reach: its chunks are closed by `flush_period_s`
    /// (larger chunks compress better; docs/recording.md, Size).
    pub chunk_size: u64,
    /// Chunk compression.
    pub compression: Compression,
    /// Barrier value at and above which a clearance line is fully green (> 0; m/s for the paper's h).
    pub h_green: f64,
    /// Simulated time (s, > 0) after which the open chunk is closed and written out before the next
    /// message: a killed run loses at most this much simulated time.
    pub flush_period_s: f64,
}

impl Default for RecordOptions {
    fn default() -> Self {
        Self {
            chunk_size: 1024 * 1024,
            compression: Compression::Zstd,
            h_green: 0.5,
            flush_period_s: 0.1,
        }
    }
}

/// Severity of a `/log` entry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogLevel {
    /// Debug.
    Debug,
    /// Info.
    Info,
    /// Warning.
    Warning,
    /// Error.
    Error,
    /// Fatal.
    Fatal,
}

impl FromStr for LogLevel {
    type Err = RecordError;

    /// Parses "debug", "info", "warning", "error" or "fatal".
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "debug" => Ok(Self::Debug),
            "info" => Ok(Self::Info),
            "warning" => Ok(Self::Warning),
            "error" => Ok(Self::Error),
            "fatal" => Ok(Self::Fatal),
            _ => Err(RecordError::UnknownLevel {
                level: s.to_string(),
            }),
        }
    }
}

impl LogLevel {
    fn proto(self) -> foxglove::messages::log::Level {
        use foxglove::messages::log::Level;
        match self {
            Self::Debug => Level::Debug,
            Self::Info => Level::Info,
            Self::Warning => Level::Warning,
            Self::Error => Level::Error,
            Self::Fatal => Level::Fatal,
        }
    }
}

/// One transform for `/tf`: the pose of frame `child` in frame `parent`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FramePose<'a> {
    /// Parent frame name.
    pub parent: &'a str,
    /// Child frame name.
    pub child: &'a str,
    /// Pose of the child in the parent (translation in m).
    pub pose: Isometry3<f64>,
}

type Writer = McapWriterHandle<SharedFile>;

/// Appends `msg` to the pending messages of `topic`; the error names the topic.
fn enqueue<T: Encode>(
    pending: &mut [Pending],
    pending_of: &HashMap<String, usize>,
    topic: &str,
    ns: u64,
    msg: &T,
) -> Result<(), String> {
    match pending_of.get(topic).and_then(|&i| pending.get_mut(i)) {
        Some(p) => p.push(ns, msg).map_err(|e| format!("{topic}: {e}")),
        None => Err(format!("{topic}: not a channel of this recording")),
    }
}

/// One channel's messages of the open chunk, encoded, not yet given to the MCAP writer.
struct Pending {
    /// The channel in the file's context (the MCAP writer's only).
    file: Arc<RawChannel>,
    /// The messages' bytes, one after the other; kept (cleared, not freed) from chunk to chunk.
    bytes: Vec<u8>,
    /// Per message: its log time (ns) and where its bytes end in `bytes`.
    messages: Vec<(u64, usize)>,
}

impl Pending {
    fn new(file: Arc<RawChannel>) -> Self {
        Self {
            file,
            bytes: Vec::new(),
            messages: Vec::new(),
        }
    }

    /// Appends `msg`, encoded; nothing on failure.
    fn push<T: Encode>(&mut self, ns: u64, msg: &T) -> Result<(), String> {
        let start = self.bytes.len();
        if let Err(e) = msg.encode(&mut self.bytes) {
            self.bytes.truncate(start);
            return Err(e.to_string());
        }
        self.messages.push((ns, self.bytes.len()));
        Ok(())
    }

    fn push_bytes(&mut self, ns: u64, data: &[u8]) {
        self.bytes.extend_from_slice(data);
        self.messages.push((ns, self.bytes.len()));
    }

    /// Gives every message to the MCAP writer, in time order, and empties the buffers. They keep their
    /// memory for the next chunk (no allocation once a channel's chunk has its size), unless a one-off
    /// (the meshes on /models) made them larger than `keep` bytes.
    fn write_out(&mut self, keep: usize) {
        let mut start = 0;
        for &(ns, end) in &self.messages {
            if let Some(data) = self.bytes.get(start..end) {
                self.file.log_with_meta(data, PartialMetadata::with_log_time(ns));
            }
            start = end;
        }
        self.bytes.clear();
        self.messages.clear();
        if self.bytes.capacity() > keep {
            self.bytes.shrink_to(keep);
        }
    }
}

/// An open recording. Finish it with [`Recorder::finish`] to see any error; dropping it finishes too.
pub struct Recorder {
    path: PathBuf,
    // Order matters for Drop: the writer is finished (explicitly) before the contexts go.
    writer: Option<Writer>,
    file: SharedFile,
    /// The channels as the live view sees them (every message at once); `tf`, `scene`, `log` and the
    /// typed and JSON channels belong to it.
    context: Arc<Context>,
    /// The MCAP writer's context: one raw channel per topic, fed chunk by chunk from `pending`.
    file_context: Arc<Context>,
    /// The open chunk's messages per channel, in the order the channels were declared.
    pending: Vec<Pending>,
    /// Topic -> its index in `pending`.
    pending_of: HashMap<String, usize>,
    tf: Channel<FrameTransforms>,
    scene: Channel<SceneUpdate>,
    log: Channel<Log>,
    json: HashMap<String, Arc<RawChannel>>,
    /// Every topic declared so far (built-in, typed and JSON).
    topics: HashSet<String>,
    flush_period_ns: u64,
    /// RecordOptions::chunk_size: the open chunk is closed once its messages reach this many bytes.
    chunk_size: u64,
    next_flush_ns: u64,
    // Messages reused from call to call so that a steady-state tick allocates (almost) nothing.
    tf_msg: FrameTransforms,
    scene_msg: SceneMessage,
    /// The robot's capsules, drawn with the static scene.
    capsules: Vec<CapsuleVisual>,
    log_msg: Log,
    json_buf: Vec<u8>,
    #[cfg(feature = "live")]
    live: Option<foxglove::WebSocketServerHandle>,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder")
            .field("path", &self.path)
            .field("open", &self.writer.is_some())
            .finish_non_exhaustive()
    }
}

impl Recorder {
    /// Creates (or truncates) the MCAP file at `path` with default options and writes `metadata`.
    /// Empty key/value maps are skipped (MCAP readers ignore them anyway).
    pub fn create(path: impl AsRef<Path>, metadata: &Metadata) -> Result<Self, RecordError> {
        Self::create_with_options(path, metadata, RecordOptions::default())
    }

    /// [`Recorder::create`] with explicit options.
    pub fn create_with_options(
        path: impl AsRef<Path>,
        metadata: &Metadata,
        options: RecordOptions,
    ) -> Result<Self, RecordError> {
        let path = path.as_ref().to_path_buf();
        if options.chunk_size == 0 {
            return Err(RecordError::InvalidOptions {
                path,
                message: "chunk_size must be > 0".into(),
            });
        }
        if !(options.flush_period_s.is_finite() && options.flush_period_s > 0.0) {
            let message = format!(
                "flush_period_s must be finite and > 0, got {}",
                options.flush_period_s
            );
            return Err(RecordError::InvalidOptions { path, message });
        }
        if !(options.h_green.is_finite() && options.h_green > 0.0) {
            let message = format!("h_green must be finite and > 0, got {}", options.h_green);
            return Err(RecordError::InvalidOptions { path, message });
        }
        let file = File::create(&path).map_err(|source| RecordError::Create {
            path: path.clone(),
            source,
        })?;
        let file = SharedFile::new(file);
        let compression = match options.compression {
            Compression::Zstd => Some(McapCompression::Zstd),
            Compression::Lz4 => Some(McapCompression::Lz4),
            Compression::None => None,
        };
        let write_options = McapWriteOptions::new()
            .compression(compression)
            .chunk_size(Some(options.chunk_size))
            // Chunks are compressed in memory and written whole, never half-written in place with a
            // length patched in later: what is on disk is always a prefix of complete records.
            .disable_seeking(true)
            // Compress on the calling thread: no worker threads on a shared machine.
            .compression_threads(0)
            .profile("nscbf");
        let context = Context::new();
        let file_context = Context::new();
        let writer = file_context
            .mcap_writer_with_options(write_options)
            .create(file.clone())
            .map_err(|e| RecordError::Write {
                path: path.clone(),
                message: e.to_string(),
            })?;
        let tf = context.channel_builder(TF_TOPIC).build::<FrameTransforms>();
        let scene = context.channel_builder(SCENE_TOPIC).build::<SceneUpdate>();
        let log = context.channel_builder(LOG_TOPIC).build::<Log>();
        let mut rec = Self {
            path,
            writer: Some(writer),
            file,
            context,
            file_context,
            pending: Vec::new(),
            pending_of: HashMap::new(),
            tf,
            scene,
            log,
            json: HashMap::new(),
            topics: HashSet::new(),
            flush_period_ns: seconds_to_nanos(options.flush_period_s).unwrap_or(u64::MAX).max(1),
            chunk_size: options.chunk_size,
            next_flush_ns: 0,
            tf_msg: FrameTransforms::default(),
            scene_msg: SceneMessage::new(options.h_green),
            capsules: Vec::new(),
            log_msg: Log::default(),
            json_buf: Vec::with_capacity(4096),
            #[cfg(feature = "live")]
            live: None,
        };
        rec.declare::<FrameTransforms>(TF_TOPIC)?;
        rec.declare::<SceneUpdate>(SCENE_TOPIC)?;
        rec.declare::<Log>(LOG_TOPIC)?;
        for (name, map) in metadata {
            rec.write_metadata(name, map)?;
        }
        rec.check()?; // the header is on disk even if nothing else ever is
        Ok(rec)
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Writes one MCAP metadata record (e.g. results known only at the end of the episode).
    pub fn write_metadata(
        &mut self,
        name: &str,
        map: &BTreeMap<String, String>,
    ) -> Result<(), RecordError> {
        self.write_pending();
        let writer = self.writer()?;
        let r = writer.write_metadata(name, map.clone());
        r.map_err(|e| self.write_error(e.to_string()))?;
        self.check()
    }

    /// Declares the robot's capsules, drawn with the static scene ([`Recorder::log_static_scene`], on
    /// `/models`) as entities `capsule/<name>` fixed in their link frames: written once, not with every
    /// `/scene` message. Replaces any earlier set; call it before `log_static_scene`.
    pub fn set_capsules(&mut self, capsules: &[CapsuleVisual]) -> Result<(), RecordError> {
        for c in capsules {
            if !(c.a.iter().chain(c.b.iter()).all(|x| x.is_finite()) && c.radius.is_finite()) {
                return Err(self.non_finite(MODELS_TOPIC, format!("capsule {}", c.name)));
            }
        }
        self.capsules = capsules.to_vec();
        Ok(())
    }

    /// Writes one `/tf` message with every given transform, stamped `t` (s).
    pub fn log_transforms<'a>(
        &mut self,
        t: f64,
        frames: impl IntoIterator<Item = FramePose<'a>>,
    ) -> Result<(), RecordError> {
        let ns = self.nanos(TF_TOPIC, t)?;
        let stamp = Some(timestamp(ns));
        let mut n = 0;
        for f in frames {
            let (p, r) = (&f.pose.translation.vector, &f.pose.rotation);
            if !(p.iter().all(|x| x.is_finite()) && r.coords.iter().all(|x| x.is_finite())) {
                return Err(
                    self.non_finite(TF_TOPIC, format!("transform {} -> {}", f.parent, f.child))
                );
            }
            if n == self.tf_msg.transforms.len() {
                self.tf_msg.transforms.push(FrameTransform::default());
            }
            let Some(m) = self.tf_msg.transforms.get_mut(n) else {
                break;
            };
            // clear + push_str keeps the strings' buffers: no allocation after the first message.
            m.parent_frame_id.clear();
            m.parent_frame_id.push_str(f.parent);
            m.child_frame_id.clear();
            m.child_frame_id.push_str(f.child);
            m.timestamp = stamp;
            // Drawn only (the exact state is on /joint_states): rounded, see scene::drawn.
            m.translation = Some(FgVector3 {
                x: drawn(p.x),
                y: drawn(p.y),
                z: drawn(p.z),
            });
            let q = quaternion(r);
            m.rotation = Some(foxglove::messages::Quaternion {
                x: drawn(q.x),
                y: drawn(q.y),
                z: drawn(q.z),
                w: drawn(q.w),
            });
            n += 1;
        }
        self.tf_msg.transforms.truncate(n);
        self.before_write(ns)?;
        self.tf.log_with_time(&self.tf_msg, ns);
        let r = enqueue(&mut self.pending, &self.pending_of, TF_TOPIC, ns, &self.tf_msg);
        r.map_err(|e| self.write_error(e))
    }

    /// Writes one `/scene` message: `state`, stamped `t` (s).
    pub fn log_scene(&mut self, t: f64, state: &SceneState<'_>) -> Result<(), RecordError> {
        let ns = self.nanos(SCENE_TOPIC, t)?;
        if let Some(what) = first_non_finite(state) {
            return Err(self.non_finite(SCENE_TOPIC, what));
        }
        self.scene_msg.update(timestamp(ns), state);
        self.before_write(ns)?;
        self.scene.log_with_time(&self.scene_msg.update, ns);
        let r = enqueue(&mut self.pending, &self.pending_of, SCENE_TOPIC, ns, &self.scene_msg.update);
        r.map_err(|e| self.write_error(e))
    }

    /// Writes the static scene once, on its own topic `/models` (so that it stays the latest message of
    /// its topic after any seek): `models` (e.g. the robot's link meshes, embedded), `boxes` and the
    /// capsules of [`Recorder::set_capsules`], each frame-locked to its frame. Call it at most once per
    /// recording.
    pub fn log_static_scene(
        &mut self,
        t: f64,
        models: &[ModelVisual],
        boxes: &[BoxVisual<'_>],
    ) -> Result<(), RecordError> {
        let ns = self.nanos(MODELS_TOPIC, t)?;
        for m in models {
            let p = &m.pose;
            if !(p.translation.vector.iter().chain(p.rotation.coords.iter()).all(|x| x.is_finite())) {
                return Err(self.non_finite(MODELS_TOPIC, format!("pose of {}", m.id)));
            }
        }
        for b in boxes {
            if !(b.center.iter().chain(b.size.iter()).chain(b.rgba.iter()).all(|x| x.is_finite())) {
                return Err(self.non_finite(MODELS_TOPIC, format!("box {}", b.id)));
            }
        }
        let channel: Channel<SceneUpdate> = self.add_channel(MODELS_TOPIC)?;
        let update = static_scene(timestamp(ns), models, boxes, &self.capsules);
        self.log_message(&channel, t, &update)
    }

    /// Writes one `/log` entry at `t` (s); `name` is the emitting component (e.g. "nscbf.safety").
    pub fn log(
        &mut self,
        t: f64,
        level: LogLevel,
        name: &str,
        message: &str,
    ) -> Result<(), RecordError> {
        let ns = self.nanos(LOG_TOPIC, t)?;
        let m = &mut self.log_msg;
        m.timestamp = Some(timestamp(ns));
        m.level = level.proto() as i32;
        m.name.clear();
        m.name.push_str(name);
        m.message.clear();
        m.message.push_str(message);
        self.before_write(ns)?;
        self.log.log_with_time(&self.log_msg, ns);
        let r = enqueue(&mut self.pending, &self.pending_of, LOG_TOPIC, ns, &self.log_msg);
        r.map_err(|e| self.write_error(e))
    }

    /// Declares a JSON channel on `topic` whose messages follow `json_schema` (a JSON Schema document,
    /// which must parse as JSON). Once per topic; the built-in topics are taken.
    pub fn register_json(
        &mut self,
        topic: &str,
        schema_name: &str,
        json_schema: &str,
    ) -> Result<(), RecordError> {
        self.writer()?;
        serde_json::from_str::<serde::de::IgnoredAny>(json_schema)
            .map_err(|source| self.json_error(topic, "schema", source))?;
        let schema = Schema::new(schema_name, "jsonschema", json_schema.as_bytes().to_vec());
        let channel = self.declare_raw(topic, "json", Some(schema))?;
        self.json.insert(topic.to_string(), channel);
        Ok(())
    }

    /// Writes `json` (one JSON document, checked to parse) on a registered JSON channel at `t` (s).
    /// The document's own time fields, if any, are the caller's.
    pub fn log_json(&mut self, topic: &str, t: f64, json: &str) -> Result<(), RecordError> {
        serde_json::from_str::<serde::de::IgnoredAny>(json)
            .map_err(|source| self.json_error(topic, "message", source))?;
        self.log_json_bytes(topic, t, json.as_bytes())
    }

    /// Serializes `value` to JSON (into a reused buffer) and writes it like [`Recorder::log_json`].
    pub fn log_json_value<T: Serialize + ?Sized>(
        &mut self,
        topic: &str,
        t: f64,
        value: &T,
    ) -> Result<(), RecordError> {
        let mut buf = std::mem::take(&mut self.json_buf);
        buf.clear();
        let r = serde_json::to_writer(&mut buf, value)
            .map_err(|source| self.json_error(topic, "message", source))
            .and_then(|()| self.log_json_bytes(topic, t, &buf));
        self.json_buf = buf;
        r
    }

    fn log_json_bytes(&mut self, topic: &str, t: f64, bytes: &[u8]) -> Result<(), RecordError> {
        let ns = self.nanos(topic, t)?;
        self.before_write(ns)?;
        let Some(channel) = self.json.get(topic) else {
            return Err(RecordError::UnknownTopic {
                path: self.path.clone(),
                topic: topic.to_string(),
            });
        };
        channel.log_with_meta(bytes, PartialMetadata::with_log_time(ns));
        self.pending_mut(topic)?.push_bytes(ns, bytes);
        Ok(())
    }

    /// Serves every channel of this recording, as it is written, on a Foxglove WebSocket server at
    /// `host:port` (port 0: any free one); returns the port. The file is written as before. Needs the
    /// `live` feature; once per recording; the server stops when the recording is finished.
    pub fn serve_live(&mut self, host: &str, port: u16) -> Result<u16, RecordError> {
        let address = format!("{host}:{port}");
        #[cfg(feature = "live")]
        {
            if self.live.is_some() {
                let message = "already serving".to_string();
                return Err(RecordError::Live { address, message });
            }
            let server = foxglove::WebSocketServer::new()
                .name("nscbf")
                .bind(host, port)
                .context(&self.context)
                .start_blocking()
                .map_err(|e| RecordError::Live {
                    address: address.clone(),
                    message: e.to_string(),
                })?;
            let port = server.port();
            self.live = Some(server);
            Ok(port)
        }
        #[cfg(not(feature = "live"))]
        {
            let message = "nscbf-record was built without its `live` feature".to_string();
            Err(RecordError::Live { address, message })
        }
    }

    /// Declares a channel of messages of type `T` (protobuf with its schema, e.g. a [`proto`] message or
    /// a `foxglove::messages` one) on `topic`; once per topic.
    pub fn add_channel<T: Encode>(&mut self, topic: &str) -> Result<Channel<T>, RecordError> {
        self.writer()?;
        self.declare::<T>(topic)
    }

    /// Claims `topic` and declares it in both contexts: the typed channel (live view) and its raw twin
    /// in the file's context, with the same schema.
    fn declare<T: Encode>(&mut self, topic: &str) -> Result<Channel<T>, RecordError> {
        let schema = T::get_schema();
        self.declare_file_channel(topic, T::get_message_encoding(), schema)?;
        Ok(self.context.channel_builder(topic).build::<T>())
    }

    /// Claims `topic` and declares a raw channel of it in both contexts; returns the live one.
    fn declare_raw(
        &mut self,
        topic: &str,
        encoding: &str,
        schema: Option<Schema>,
    ) -> Result<Arc<RawChannel>, RecordError> {
        self.declare_file_channel(topic, encoding.to_string(), schema.clone())?;
        self.context
            .channel_builder(topic)
            .message_encoding(encoding)
            .schema(schema)
            .build_raw()
            .map_err(|e| self.write_error(format!("{topic}: {e}")))
    }

    fn declare_file_channel(
        &mut self,
        topic: &str,
        encoding: String,
        schema: Option<Schema>,
    ) -> Result<(), RecordError> {
        self.claim_topic(topic)?;
        let file = self
            .file_context
            .channel_builder(topic)
            .message_encoding(encoding)
            .schema(schema)
            .build_raw()
            .map_err(|e| self.write_error(format!("{topic}: {e}")))?;
        self.pending_of.insert(topic.to_string(), self.pending.len());
        self.pending.push(Pending::new(file));
        Ok(())
    }

    fn pending_mut(&mut self, topic: &str) -> Result<&mut Pending, RecordError> {
        match self.pending_of.get(topic).and_then(|&i| self.pending.get_mut(i)) {
            Some(p) => Ok(p),
            None => Err(RecordError::UnknownTopic {
                path: self.path.clone(),
                topic: topic.to_string(),
            }),
        }
    }

    /// Gives the open chunk's messages to the MCAP writer, channel by channel.
    fn write_pending(&mut self) {
        let keep = usize::try_from(self.chunk_size).unwrap_or(usize::MAX);
        for p in &mut self.pending {
            p.write_out(keep);
        }
    }

    /// Writes `msg` on a channel from [`Recorder::add_channel`] at `t` (s), the log and publish time.
    pub fn log_message<T: Encode>(
        &mut self,
        channel: &Channel<T>,
        t: f64,
        msg: &T,
    ) -> Result<(), RecordError> {
        let ns = self.nanos(channel.topic(), t)?;
        self.before_write(ns)?;
        channel.log_with_time(msg, ns);
        let r = enqueue(&mut self.pending, &self.pending_of, channel.topic(), ns, msg);
        r.map_err(|e| self.write_error(e))
    }

    /// Stores a file in the recording (an MCAP attachment, e.g. the URDF or the scenario), stamped `t`.
    pub fn attach(
        &mut self,
        name: &str,
        media_type: &str,
        t: f64,
        data: &[u8],
    ) -> Result<(), RecordError> {
        let ns = self.nanos("attachment", t)?;
        self.write_pending();
        let writer = self.writer()?;
        let r = writer.attach(&McapAttachment {
            log_time: ns,
            create_time: ns,
            name: name.to_string(),
            media_type: media_type.to_string(),
            data: Cow::Borrowed(data),
        });
        r.map_err(|e| self.write_error(format!("attachment {name}: {e}")))?;
        self.check()
    }

    fn claim_topic(&mut self, topic: &str) -> Result<(), RecordError> {
        if !self.topics.insert(topic.to_string()) {
            return Err(RecordError::DuplicateTopic {
                path: self.path.clone(),
                topic: topic.to_string(),
            });
        }
        Ok(())
    }

    /// Before a message at `ns`: once the open chunk spans the flush period of simulated time, or its
    /// messages reach the chunk size, close it and write it out, so that a kill loses at most that much.
    fn before_write(&mut self, ns: u64) -> Result<(), RecordError> {
        self.writer()?;
        if ns >= self.next_flush_ns {
            if self.next_flush_ns > 0 {
                self.flush()?;
            }
            self.next_flush_ns = ns.saturating_add(self.flush_period_ns);
        } else if self.pending.iter().map(|p| p.bytes.len() as u64).sum::<u64>() >= self.chunk_size {
            self.flush()?;
        }
        Ok(())
    }

    /// Closes the current chunk and flushes it to the file: everything written so far survives a kill.
    /// Costs some compression ratio if called very often.
    pub fn flush(&mut self) -> Result<(), RecordError> {
        self.writer()?;
        self.write_pending();
        let writer = self.writer()?;
        let r = writer.flush();
        r.map_err(|e| self.writer_error(&e))?;
        self.check()
    }

    /// Writes the summary and footer and closes the file.
    pub fn finish(mut self) -> Result<(), RecordError> {
        self.close()
    }

    fn close(&mut self) -> Result<(), RecordError> {
        #[cfg(feature = "live")]
        if let Some(server) = self.live.take() {
            server.stop().wait_blocking();
        }
        if self.writer.is_some() {
            self.write_pending();
        }
        let Some(writer) = self.writer.take() else {
            return Ok(());
        };
        match writer.close() {
            Ok(mut file) => {
                use std::io::Write;
                file.flush().map_err(|e| self.write_error(e.to_string()))?;
                self.check()
            }
            Err(e) => Err(self.writer_error(&e)),
        }
    }

    /// A failure of the MCAP writer, as the first error the file saw when there is one (the writer's own
    /// message does not say which: "I/O error from writing, ..."), else with its chain of causes.
    fn writer_error(&self, e: &(dyn std::error::Error + 'static)) -> RecordError {
        if let Err(first) = self.check() {
            return first;
        }
        let mut message = e.to_string();
        let mut cause = e.source();
        while let Some(c) = cause {
            message = format!("{message}: {c}");
            cause = c.source();
        }
        self.write_error(message)
    }

    fn writer(&self) -> Result<&Writer, RecordError> {
        self.writer.as_ref().ok_or_else(|| RecordError::Finished {
            path: self.path.clone(),
        })
    }

    /// Puts every chunk the writer completed into the file, and reports the first write error.
    fn check(&self) -> Result<(), RecordError> {
        self.file
            .drain()
            .map_err(|message| self.write_error(message))
    }

    fn write_error(&self, message: String) -> RecordError {
        RecordError::Write {
            path: self.path.clone(),
            message,
        }
    }

    fn json_error(
        &self,
        topic: &str,
        what: &'static str,
        source: serde_json::Error,
    ) -> RecordError {
        RecordError::Json {
            path: self.path.clone(),
            topic: topic.to_string(),
            what,
            source,
        }
    }

    fn non_finite(&self, topic: &str, what: String) -> RecordError {
        RecordError::NonFinite {
            path: self.path.clone(),
            topic: topic.to_string(),
            what,
        }
    }

    pub(crate) fn nanos(&self, topic: &str, t: f64) -> Result<u64, RecordError> {
        seconds_to_nanos(t).ok_or_else(|| RecordError::InvalidTime {
            path: self.path.clone(),
            topic: topic.to_string(),
            t,
        })
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        // Errors cannot be reported from drop; call finish() to see them.
        let _ = self.close();
    }
}

/// Simulation time (s) to nanoseconds, rounded to the nearest; `None` unless finite and in [0, 2^32) s
/// (the range of a Foxglove timestamp's seconds).
pub fn seconds_to_nanos(t: f64) -> Option<u64> {
    if t.is_finite() && (0.0..=f64::from(u32::MAX)).contains(&t) {
        // In range: t * 1e9 < 4.3e18 < u64::MAX, so the cast is exact up to f64 rounding.
        Some((t * 1e9).round() as u64)
    } else {
        None
    }
}

fn timestamp(ns: u64) -> Timestamp {
    let sec = u32::try_from(ns / 1_000_000_000).unwrap_or(u32::MAX);
    // ns % 1e9 < 1e9 always fits; new_checked only fails on a carry, which cannot happen here.
    Timestamp::new_checked(sec, (ns % 1_000_000_000) as u32).unwrap_or(Timestamp::MAX)
}
