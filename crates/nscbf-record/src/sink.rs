//! The file under the MCAP writer: a buffer that the recorder drains to the file after every message.
//!
//! Two reasons. The foxglove sink swallows write errors (it only traces them), so a full disk would go
//! unnoticed until `finish`; here the first error is kept and reported at the next call. And a
//! `BufWriter` would hold completed chunks in the process, lost on a kill; draining after every
//! message puts each chunk in the file as soon as the writer completes it (messages inside the open
//! chunk live in the MCAP writer's own buffer and never touch this one, so a drain is rare).

use std::fs::File;
use std::io::{self, Seek, SeekFrom, Write};
use std::sync::{Arc, Mutex, MutexGuard};

/// Above this many buffered bytes a write goes through at once (e.g. the summary at finish).
const SPILL: usize = 1 << 20;

#[derive(Debug)]
struct Inner {
    file: File,
    buf: Vec<u8>,
    /// Logical position: bytes written to the file plus bytes buffered.
    pos: u64,
    error: Option<String>,
}

impl Inner {
    fn drain(&mut self) -> io::Result<()> {
        if let Some(e) = &self.error {
            return Err(io::Error::other(e.clone()));
        }
        if self.buf.is_empty() {
            return Ok(());
        }
        let r = self.file.write_all(&self.buf);
        self.buf.clear();
        self.keep(r)
    }

    fn keep<T>(&mut self, r: io::Result<T>) -> io::Result<T> {
        if let Err(e) = &r {
            self.error.get_or_insert_with(|| e.to_string());
        }
        r
    }
}

/// One file shared by the writer half (inside the MCAP sink) and the recorder half.
#[derive(Debug, Clone)]
pub(crate) struct SharedFile(Arc<Mutex<Inner>>);

impl SharedFile {
    pub(crate) fn new(file: File) -> Self {
        Self(Arc::new(Mutex::new(Inner {
            file,
            buf: Vec::with_capacity(SPILL),
            pos: 0,
            error: None,
        })))
    }

    fn lock(&self) -> MutexGuard<'_, Inner> {
        // A panic while holding the lock leaves plain bytes behind, still consistent: keep going.
        self.0
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Writes out whatever the MCAP writer has completed; the first error ever seen, as text.
    pub(crate) fn drain(&self) -> Result<(), String> {
        let mut inner = self.lock();
        inner.drain().map_err(|e| e.to_string())
    }
}

impl Write for SharedFile {
    fn write(&mut self, data: &[u8]) -> io::Result<usize> {
        let mut inner = self.lock();
        if let Some(e) = &inner.error {
            return Err(io::Error::other(e.clone()));
        }
        inner.buf.extend_from_slice(data);
        inner.pos += data.len() as u64;
        if inner.buf.len() >= SPILL {
            inner.drain()?;
        }
        Ok(data.len())
    }

    fn flush(&mut self) -> io::Result<()> {
        let mut inner = self.lock();
        inner.drain()?;
        let r = inner.file.flush();
        inner.keep(r)
    }
}

impl Seek for SharedFile {
    fn seek(&mut self, to: SeekFrom) -> io::Result<u64> {
        let mut inner = self.lock();
        if to == SeekFrom::Current(0) {
            return Ok(inner.pos); // stream_position(): no need to touch the file
        }
        inner.drain()?;
        let r = inner.file.seek(to);
        let pos = inner.keep(r)?;
        inner.pos = pos;
        Ok(pos)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Read;

    #[test]
    fn buffers_until_drained_and_tracks_the_position() -> io::Result<()> {
        let path = std::env::temp_dir().join(format!("nscbf-sink-{}.bin", std::process::id()));
        let mut w = SharedFile::new(File::create(&path)?);
        let reader = w.clone();
        w.write_all(b"hello ")?;
        assert_eq!(w.stream_position()?, 6);
        assert_eq!(
            std::fs::metadata(&path)?.len(),
            0,
            "nothing written before the drain"
        );
        reader.drain().map_err(io::Error::other)?;
        assert_eq!(std::fs::metadata(&path)?.len(), 6);
        w.write_all(b"world")?;
        w.flush()?;
        let mut s = String::new();
        File::open(&path)?.read_to_string(&mut s)?;
        assert_eq!(s, "hello world");
        std::fs::remove_file(&path)
    }
}
