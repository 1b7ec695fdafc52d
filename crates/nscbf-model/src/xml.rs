//! A minimal XML element scanner, used only to see what the URDF actually *contains*.
//!
//! urdf-rs fills a missing `<axis>` with (1, 0, 0), a missing `<limit>` with zeros and a missing
//! `<inertial>` with mass 0, so presence cannot be read from its output. This scanner records, for every
//! element, its name, attributes, depth and parent; comments, processing instructions, DOCTYPE and CDATA
//! are skipped. It runs before urdf-rs, whose parse then rejects anything that is not well-formed XML,
//! so the scanner only has to be right on documents urdf-rs accepts.

/// One element: tag name, attributes as written (entities not decoded), parent element index.
#[derive(Debug)]
pub(crate) struct Element<'a> {
    pub name: &'a str,
    pub attrs: Vec<(&'a str, &'a str)>,
    pub parent: Option<usize>,
}

impl<'a> Element<'a> {
    /// The value of attribute `key`, if present.
    pub fn attr(&self, key: &str) -> Option<&'a str> {
        self.attrs.iter().find(|(k, _)| *k == key).map(|(_, v)| *v)
    }
}

/// Deepest element nesting accepted. A URDF needs 5 (robot/link/collision/geometry/capsule); the limit
/// is what stops a hostile file before urdf-rs, whose parser recurses once per level and overflows the
/// stack at about 15,000.
pub(crate) const MAX_DEPTH: usize = 64;
/// Most elements accepted (the Panda's URDF has about 200; a large robot with transmissions and plugins a
/// few thousand).
pub(crate) const MAX_ELEMENTS: usize = 100_000;

/// All elements of `xml` in document order, or a message saying where the scan failed. Iterative, with
/// the depth and element-count limits above checked as it goes.
pub(crate) fn scan(xml: &str) -> Result<Vec<Element<'_>>, String> {
    let mut out: Vec<Element<'_>> = Vec::new();
    let mut stack: Vec<usize> = Vec::new();
    let mut rest = xml;
    while let Some(lt) = rest.find('<') {
        if out.len() > MAX_ELEMENTS {
            return Err(format!("more than {MAX_ELEMENTS} elements (the limit for a URDF)"));
        }
        if stack.len() > MAX_DEPTH {
            let path: Vec<&str> = stack.iter().take(3).filter_map(|&i| out.get(i).map(|e| e.name)).collect();
            return Err(format!(
                "elements nested deeper than {MAX_DEPTH} levels (below <{}> ...; the limit for a URDF)",
                path.join("><")
            ));
        }
        rest = &rest[lt..];
        // Skip the constructs that are not elements.
        let skip_to = |rest: &str, open: &str, close: &str| -> Option<Result<usize, String>> {
            rest.starts_with(open).then(|| {
                rest.find(close)
                    .map(|i| i + close.len())
                    .ok_or_else(|| format!("unterminated {open}"))
            })
        };
        let skipped = skip_to(rest, "<!--", "-->")
            .or_else(|| skip_to(rest, "<![CDATA[", "]]>"))
            .or_else(|| skip_to(rest, "<?", "?>"))
            .or_else(|| skip_to(rest, "<!", ">"));
        if let Some(end) = skipped {
            rest = &rest[end?..];
            continue;
        }
        let gt = tag_end(rest).ok_or("unterminated tag")?;
        let tag = &rest[1..gt];
        rest = &rest[gt + 1..];
        if let Some(name) = tag.strip_prefix('/') {
            let open = stack
                .pop()
                .ok_or_else(|| format!("unmatched </{}>", name.trim()))?;
            if out.get(open).map(|e| e.name) != Some(name.trim()) {
                return Err(format!("mismatched </{}>", name.trim()));
            }
            continue;
        }
        let self_closing = tag.ends_with('/');
        let body = tag.strip_suffix('/').unwrap_or(tag);
        let name_end = body.find(|c: char| c.is_whitespace()).unwrap_or(body.len());
        let name = &body[..name_end];
        if name.is_empty() {
            return Err("empty tag name".into());
        }
        let attrs = parse_attrs(&body[name_end..])?;
        out.push(Element {
            name,
            attrs,
            parent: stack.last().copied(),
        });
        if !self_closing {
            stack.push(out.len() - 1);
        }
    }
    if let Some(open) = stack.last().and_then(|&i| out.get(i)) {
        return Err(format!("unclosed <{}>", open.name));
    }
    Ok(out)
}

/// Index of the `>` that ends the tag starting at `s[0] == '<'`, ignoring `>` inside quoted values.
fn tag_end(s: &str) -> Option<usize> {
    let mut quote: Option<char> = None;
    for (i, c) in s.char_indices() {
        match (quote, c) {
            (None, '"' | '\'') => quote = Some(c),
            (Some(q), c) if c == q => quote = None,
            (None, '>') => return Some(i),
            _ => {}
        }
    }
    None
}

/// `key="value"` pairs (single or double quotes, whitespace around `=` allowed).
fn parse_attrs(mut s: &str) -> Result<Vec<(&str, &str)>, String> {
    let mut attrs = Vec::new();
    loop {
        s = s.trim_start();
        if s.is_empty() {
            return Ok(attrs);
        }
        let eq = s
            .find('=')
            .ok_or_else(|| format!("attribute without value near '{s}'"))?;
        let key = s[..eq].trim();
        let after = s[eq + 1..].trim_start();
        let q = after
            .chars()
            .next()
            .filter(|c| *c == '"' || *c == '\'')
            .ok_or("unquoted attribute value")?;
        let close = after[1..].find(q).ok_or("unterminated attribute value")?;
        attrs.push((key, &after[1..1 + close]));
        s = &after[close + 2..];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scans_nesting_attributes_and_skips_comments() {
        let xml = r#"<?xml version="1.0"?>
            <!-- <joint name="commented"/> -->
            <robot name='r'><joint name="j" type="revolute"><axis xyz = "0 0 1"/>
            <limit lower="-1" upper="1"/></joint><link name="a>b"/></robot>"#;
        let els = scan(xml).expect("well-formed");
        let names: Vec<_> = els.iter().map(|e| e.name).collect();
        assert_eq!(names, ["robot", "joint", "axis", "limit", "link"]);
        assert_eq!(els[1].attr("type"), Some("revolute"));
        assert_eq!(els[2].attr("xyz"), Some("0 0 1"));
        assert_eq!(els[2].parent, Some(1));
        assert_eq!(els[4].parent, Some(0));
        assert_eq!(els[4].attr("name"), Some("a>b"));
        assert_eq!(els[3].attr("effort"), None);
    }

    #[test]
    fn rejects_deep_nesting_and_too_many_elements_without_recursing() {
        // 200,000 levels: a recursive parser would overflow the stack long before.
        let deep = format!("<robot>{}{}</robot>", "<a>".repeat(200_000), "</a>".repeat(200_000));
        let e = scan(&deep).err().unwrap_or_default();
        assert!(e.contains("nested deeper than 64"), "{e}");
        let ok = format!("<robot>{}{}</robot>", "<a>".repeat(MAX_DEPTH - 1), "</a>".repeat(MAX_DEPTH - 1));
        assert!(scan(&ok).is_ok());
        let wide = format!("<robot>{}</robot>", "<a/>".repeat(MAX_ELEMENTS + 1));
        let e = scan(&wide).err().unwrap_or_default();
        assert!(e.contains("more than 100000 elements"), "{e}");
    }

    #[test]
    fn rejects_mismatched_tags() {
        assert!(scan("<robot><link></robot>").is_err());
        assert!(scan("<robot>").is_err());
    }
}
