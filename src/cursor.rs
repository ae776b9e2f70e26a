//! A cursor over a byte slice that reads little-endian fields and fails, instead of
//! panicking, when the slice is short: what the binary file readers (`tagger::stored`,
//! `train::frames`) decode their records with. Pure.

/// Reads `data` from `at` on.
pub(crate) struct Cursor<'a> {
    pub(crate) data: &'a [u8],
    pub(crate) at: usize,
}

impl<'a> Cursor<'a> {
    pub(crate) fn new(data: &'a [u8]) -> Cursor<'a> {
        Cursor { data, at: 0 }
    }

    /// The next `n` bytes; an error naming the offset when fewer are left.
    pub(crate) fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.data.len()).ok_or_else(|| {
            format!("truncated at byte {} (wanted {n} more of {})", self.at, self.data.len())
        })?;
        let s = &self.data[self.at..end];
        self.at = end;
        Ok(s)
    }

    pub(crate) fn u32(&mut self) -> Result<u32, String> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")))
    }

    pub(crate) fn u64(&mut self) -> Result<u64, String> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().expect("8 bytes")))
    }

    /// Whether every byte was read.
    pub(crate) fn done(&self) -> bool {
        self.at == self.data.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_read_in_order_and_a_short_slice_is_an_error() {
        let bytes = [1, 0, 0, 0, 2, 0, 0, 0, 0, 0, 0, 0, 9];
        let mut c = Cursor::new(&bytes);
        assert_eq!((c.u32(), c.u64()), (Ok(1), Ok(2)));
        assert!(!c.done());
        assert_eq!(c.u32().unwrap_err(), "truncated at byte 12 (wanted 4 more of 13)");
        assert_eq!(c.take(1), Ok(&[9u8][..]));
        assert!(c.done());
        assert!(Cursor { data: &bytes, at: usize::MAX }.take(2).is_err());
    }
}
