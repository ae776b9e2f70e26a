//! A reader of OMG CDR, the encoding of ROS 2 messages in MCAP (`message_encoding` `cdr`):
//! a 4-byte encapsulation header, then the fields in order, each aligned to its own size
//! relative to the end of that header.

/// What can be wrong with CDR data. Offsets count from the start of the message.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CdrError {
    #[error("message ends at byte {at} while reading {what}")]
    Truncated { at: usize, what: &'static str },
    #[error("unknown CDR encapsulation {0:#06x}")]
    Encapsulation(u16),
    #[error("{0} is not UTF-8")]
    Utf8(&'static str),
    #[error("{what}: {len} elements cannot fit in the {left} bytes left")]
    Sequence { what: &'static str, len: u32, left: usize },
}

/// A cursor over one CDR message.
pub struct Cdr<'a> {
    buf: &'a [u8],
    pos: usize,
    big_endian: bool,
}

macro_rules! primitive {
    ($name:ident, $t:ty, $n:literal) => {
        pub fn $name(&mut self, what: &'static str) -> Result<$t, CdrError> {
            let b: [u8; $n] = self.take($n, $n, what)?.try_into().expect("took the type's size");
            Ok(if self.big_endian { <$t>::from_be_bytes(b) } else { <$t>::from_le_bytes(b) })
        }
    };
}

impl<'a> Cdr<'a> {
    /// Reads the encapsulation header (plain or parameter-list CDR, either byte order).
    pub fn new(message: &'a [u8]) -> Result<Cdr<'a>, CdrError> {
        if message.len() < 4 {
            return Err(CdrError::Truncated { at: message.len(), what: "CDR encapsulation header" });
        }
        let kind = u16::from_be_bytes([message[0], message[1]]);
        let big_endian = match kind {
            0x0000 | 0x0002 => true,  // CDR_BE, PL_CDR_BE
            0x0001 | 0x0003 => false, // CDR_LE, PL_CDR_LE
            other => return Err(CdrError::Encapsulation(other)),
        };
        Ok(Cdr { buf: &message[4..], pos: 0, big_endian })
    }

    /// The next `n` bytes, after padding to `align`.
    pub fn take(&mut self, n: usize, align: usize, what: &'static str) -> Result<&'a [u8], CdrError> {
        let start = self.pos.next_multiple_of(align);
        let end = start.checked_add(n).filter(|&e| e <= self.buf.len());
        let end = end.ok_or(CdrError::Truncated { at: self.buf.len() + 4, what })?;
        self.pos = end;
        Ok(&self.buf[start..end])
    }

    pub fn u8(&mut self, what: &'static str) -> Result<u8, CdrError> {
        Ok(self.take(1, 1, what)?[0])
    }

    primitive!(u32, u32, 4);
    primitive!(i32, i32, 4);
    primitive!(f64, f64, 8);

    /// A string: its length (with the terminating NUL), then its bytes.
    pub fn string(&mut self, what: &'static str) -> Result<&'a str, CdrError> {
        let len = self.u32(what)? as usize;
        let bytes = self.take(len, 1, what)?;
        let bytes = bytes.strip_suffix(&[0]).unwrap_or(bytes);
        std::str::from_utf8(bytes).map_err(|_| CdrError::Utf8(what))
    }

    /// A sequence's length, refused when `min_element_bytes` per element cannot fit in
    /// what is left (so a corrupt length allocates nothing).
    pub fn sequence(&mut self, what: &'static str, min_element_bytes: usize) -> Result<usize, CdrError> {
        let len = self.u32(what)?;
        let left = self.buf.len() - self.pos;
        if (len as usize).saturating_mul(min_element_bytes) > left {
            return Err(CdrError::Sequence { what, len, left });
        }
        Ok(len as usize)
    }

    /// A `builtin_interfaces/msg/Time` (`int32 sec`, `uint32 nanosec`) as ns since the
    /// epoch; `None` for a negative or zero stamp (not set).
    pub fn time(&mut self, what: &'static str) -> Result<Option<u64>, CdrError> {
        let sec = self.i32(what)?;
        let nsec = self.u32(what)?;
        Ok((sec > 0 || (sec == 0 && nsec > 0)).then(|| sec as u64 * 1_000_000_000 + u64::from(nsec)))
    }
}

/// A writer of little-endian CDR, for tests and for feeding the reader ROS-shaped data.
pub struct CdrWriter(Vec<u8>);

impl Default for CdrWriter {
    fn default() -> Self {
        CdrWriter(vec![0, 1, 0, 0])
    }
}

impl CdrWriter {
    fn align(&mut self, n: usize) {
        while !(self.0.len() - 4).is_multiple_of(n) {
            self.0.push(0);
        }
    }

    pub fn u8(&mut self, v: u8) {
        self.0.push(v);
    }

    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.0.extend_from_slice(&v.to_le_bytes());
    }

    pub fn f64(&mut self, v: f64) {
        self.align(8);
        self.0.extend_from_slice(&v.to_le_bytes());
    }

    pub fn bytes(&mut self, b: &[u8]) {
        self.0.extend_from_slice(b);
    }

    pub fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.0.extend_from_slice(s.as_bytes());
        self.0.push(0);
    }

    pub fn time(&mut self, ns: u64) {
        self.u32((ns / 1_000_000_000) as u32);
        self.u32((ns % 1_000_000_000) as u32);
    }

    pub fn finish(self) -> Vec<u8> {
        self.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_are_aligned_from_the_end_of_the_header() {
        let mut w = CdrWriter::default();
        w.u8(7);
        w.f64(2.5);
        w.string("base_link");
        let bytes = w.finish();
        // 1 byte, 7 of padding, the f64.
        assert_eq!(bytes.len(), 4 + 8 + 8 + 4 + 10);
        let mut c = Cdr::new(&bytes).unwrap();
        assert_eq!(c.u8("a").unwrap(), 7);
        assert_eq!(c.f64("b").unwrap(), 2.5);
        assert_eq!(c.string("c").unwrap(), "base_link");
        assert!(matches!(c.u8("d"), Err(CdrError::Truncated { what: "d", .. })));
    }

    #[test]
    fn a_sequence_longer_than_the_message_is_refused_before_allocating() {
        let mut w = CdrWriter::default();
        w.u32(u32::MAX);
        let bytes = w.finish();
        let err = Cdr::new(&bytes).unwrap().sequence("transforms", 60).unwrap_err();
        assert_eq!(err, CdrError::Sequence { what: "transforms", len: u32::MAX, left: 0 });
    }

    #[test]
    fn unset_stamps_are_none() {
        let mut w = CdrWriter::default();
        w.time(0);
        w.time(1_500_000_000);
        let bytes = w.finish();
        let mut c = Cdr::new(&bytes).unwrap();
        assert_eq!(c.time("t").unwrap(), None);
        assert_eq!(c.time("t").unwrap(), Some(1_500_000_000));
    }
}
