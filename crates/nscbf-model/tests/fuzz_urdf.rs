//! Fuzzing the URDF loader (proptest, stable toolchain): whatever the text, loading returns a model or an
//! error with a message, never panics or overflows the stack; a model that loads has finite dynamics.
//! `make test` runs the default 256 cases per property; `make fuzz` sets PROPTEST_CASES for a long run.

use nscbf_model::{RobotData, RobotModel, Vec7};
use proptest::prelude::*;

const URDF: &str = include_str!("../../../models/panda.urdf");

/// Loads and, when it loads, runs the dynamics at the joint-range middle: everything must be finite.
fn load_checked(xml: &str) -> Result<(), TestCaseError> {
    match RobotModel::from_urdf_str(xml, "panda_hand_tcp") {
        Ok(model) => {
            let mut data = RobotData::new(&model);
            model.update(&mut data, &model.q_mid(), &Vec7::from_element(0.5));
            let finite = data.mass.iter().chain(data.coriolis.iter()).chain(data.gravity.iter()).all(|x| x.is_finite());
            prop_assert!(finite, "a model that loads must have finite M, C, G");
        }
        Err(e) => prop_assert!(!e.to_string().is_empty()),
    }
    Ok(())
}

/// Byte offsets of every attribute value in the Panda URDF (the text between quotes).
fn value_spans() -> Vec<(usize, usize)> {
    let mut spans = Vec::new();
    let mut open = None;
    for (i, c) in URDF.char_indices() {
        if c == '"' {
            match open.take() {
                Some(start) => spans.push((start, i)),
                None => open = Some(i + 1),
            }
        }
    }
    spans
}

/// Replacement values: numbers of every magnitude and sign, the non-finite ones, garbage.
fn value() -> impl Strategy<Value = String> {
    prop_oneof![
        any::<f64>().prop_map(|x| format!("{x:e}")),
        (-1e3..1e3f64).prop_map(|x| x.to_string()),
        Just("nan".to_string()),
        Just("-inf".to_string()),
        Just("5e-324".to_string()),
        Just("".to_string()),
        "[ -~]{0,12}",
        (any::<f64>(), any::<f64>(), any::<f64>()).prop_map(|(a, b, c)| format!("{a} {b} {c}")),
    ]
}

/// A structural edit: delete, duplicate or insert a span of text (tags get torn, elements repeated).
fn splice() -> impl Strategy<Value = (usize, usize, String)> {
    (0..URDF.len(), 0usize..400, prop_oneof![Just(String::new()), "[<>/=\" a-z0-9]{1,20}"])
}

fn at_char_boundary(i: usize) -> usize {
    (0..=i).rev().find(|&k| URDF.is_char_boundary(k)).unwrap_or(0)
}

proptest! {
    #[test]
    fn arbitrary_text_gives_an_error_not_a_panic(text in "\\PC{0,2000}") {
        load_checked(&text)?;
    }

    #[test]
    fn arbitrary_xml_like_text_gives_an_error_not_a_panic(text in "(<[a-z]{1,6}( [a-z]{1,4}=\"[^\"]{0,8}\")?/?>|</[a-z]{1,6}>|[a-z0-9 .-]{0,6}){0,200}") {
        load_checked(&format!("<robot name=\"r\">{text}</robot>"))?;
    }

    #[test]
    fn panda_with_mutated_values_loads_or_names_the_fault(edits in prop::collection::vec((any::<prop::sample::Index>(), value()), 1..6)) {
        let spans = value_spans();
        let mut picked: Vec<((usize, usize), String)> = edits.into_iter().map(|(i, v)| (*i.get(&spans), v)).collect();
        picked.sort_by_key(|((start, _), _)| std::cmp::Reverse(*start));
        picked.dedup_by_key(|((start, _), _)| *start);
        let mut xml = URDF.to_string();
        for ((start, end), v) in picked {
            xml.replace_range(start..end, &v);
        }
        load_checked(&xml)?;
    }

    #[test]
    fn panda_with_torn_structure_loads_or_names_the_fault(edits in prop::collection::vec(splice(), 1..4)) {
        let mut xml = URDF.to_string();
        for (at, len, insert) in edits {
            let start = at_char_boundary(at.min(xml.len()));
            let end = at_char_boundary((start + len).min(xml.len())).max(start);
            if xml.is_char_boundary(start) && xml.is_char_boundary(end) {
                xml.replace_range(start..end, &insert);
            }
        }
        load_checked(&xml)?;
    }

    #[test]
    fn nesting_of_any_depth_is_refused_or_loaded(depth in 0usize..100_000) {
        let xml = URDF.replacen("<link name=\"panda_link8\">",
            &format!("<link name=\"panda_link8\">{}{}", "<x>".repeat(depth), "</x>".repeat(depth)), 1);
        load_checked(&xml)?;
    }
}
