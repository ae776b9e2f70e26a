//! A log's content identity: the same for the same recording wherever its file lies (moved,
//! copied to another machine, mounted elsewhere), different for different recordings.
//!
//! An MCAP file's summary section indexes the whole file: its channels and schemas, each
//! chunk's time range, offset and sizes, the message counts, and the attachments and
//! metadata records with their offsets. So the identity is XXH3-128 of the file size and
//! the summary section's bytes (`mcap:...`); a file without a summary (a recording cut off
//! before its end was written) is identified by XXH3-128 of its size and its first and last
//! MiB (`head:...`). Reading it costs a seek and a few kilobytes. IO: reads the file.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

/// `MAGIC` ends every MCAP file; the footer record comes right before it.
const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";
/// Footer: opcode 0x02, its length (u64, 20), summary start (u64), summary offset start
/// (u64), summary CRC (u32).
const FOOTER_LEN: u64 = 1 + 8 + 20;
const EDGE: u64 = 1 << 20;

/// The content identity of the log file at `path`.
pub fn content_id(path: &Path) -> std::io::Result<String> {
    let mut f = File::open(path)?;
    let len = f.metadata()?.len();
    let mut hasher = twox_hash::XxHash3_128::new();
    hasher.write(&len.to_le_bytes());
    if let Some(summary) = summary_range(&mut f, len)? {
        let mut bytes = vec![0u8; (summary.1 - summary.0) as usize];
        f.seek(SeekFrom::Start(summary.0))?;
        f.read_exact(&mut bytes)?;
        hasher.write(&bytes);
        return Ok(format!("mcap:{:032x}", hasher.finish_128()));
    }
    let mut head = vec![0u8; len.min(EDGE) as usize];
    f.seek(SeekFrom::Start(0))?;
    f.read_exact(&mut head)?;
    hasher.write(&head);
    let tail_from = len.saturating_sub(EDGE).max(head.len() as u64);
    let mut tail = vec![0u8; (len - tail_from) as usize];
    f.seek(SeekFrom::Start(tail_from))?;
    f.read_exact(&mut tail)?;
    hasher.write(&tail);
    Ok(format!("head:{:032x}", hasher.finish_128()))
}

/// The byte range of the summary section, from the footer; None without a footer or a
/// summary, or with a footer that points outside the file.
fn summary_range(f: &mut File, len: u64) -> std::io::Result<Option<(u64, u64)>> {
    let tail = FOOTER_LEN + MAGIC.len() as u64;
    if len < tail + MAGIC.len() as u64 {
        return Ok(None);
    }
    let mut buf = [0u8; (FOOTER_LEN + 8) as usize];
    f.seek(SeekFrom::Start(len - tail))?;
    f.read_exact(&mut buf)?;
    let (footer, magic) = buf.split_at(FOOTER_LEN as usize);
    if magic != MAGIC
        || footer[0] != 0x02
        || u64::from_le_bytes(footer[1..9].try_into().expect("8 bytes")) != 20
    {
        return Ok(None);
    }
    let start = u64::from_le_bytes(footer[9..17].try_into().expect("8 bytes"));
    let end = len - tail;
    Ok((start >= MAGIC.len() as u64 && start < end).then_some((start, end)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_identity_follows_the_content_not_the_path() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b, c) = (dir.path().join("a.mcap"), dir.path().join("b.mcap"), dir.path().join("c.mcap"));
        // A file shaped as MCAP: magic, data, a summary, the footer pointing at it, magic.
        let file = |summary: &[u8]| {
            let mut v = MAGIC.to_vec();
            v.extend_from_slice(b"data records");
            let start = v.len() as u64;
            v.extend_from_slice(summary);
            v.push(0x02);
            v.extend_from_slice(&20u64.to_le_bytes());
            v.extend_from_slice(&start.to_le_bytes());
            v.extend_from_slice(&0u64.to_le_bytes());
            v.extend_from_slice(&0u32.to_le_bytes());
            v.extend_from_slice(MAGIC);
            v
        };
        std::fs::write(&a, file(b"summary one")).unwrap();
        std::fs::write(&b, file(b"summary one")).unwrap();
        std::fs::write(&c, file(b"summary two")).unwrap();
        let (ia, ib, ic) = (content_id(&a).unwrap(), content_id(&b).unwrap(), content_id(&c).unwrap());
        assert!(ia.starts_with("mcap:"), "{ia}");
        assert_eq!(ia, ib);
        assert_ne!(ia, ic);
        // Cut off before the footer: identified by its bytes.
        let cut = file(b"summary one");
        std::fs::write(&a, &cut[..cut.len() - 10]).unwrap();
        let cut_id = content_id(&a).unwrap();
        assert!(cut_id.starts_with("head:"), "{cut_id}");
        assert_eq!(cut_id, content_id(&a).unwrap());
        assert!(content_id(&dir.path().join("missing.mcap")).is_err());
    }
}
