//! XML plumbing shared by the SUMO readers (network, polygon, FCD and route files):
//! decoded attributes, numbers and shapes, and opening a plain or gzipped file for
//! streaming (gzip decoded in-process with flate2).

use std::fs::File;
use std::io::{BufRead, BufReader};
use std::path::Path;

use flate2::bufread::MultiGzDecoder;
use quick_xml::events::BytesStart;
use quick_xml::Reader;

use super::NetError;
use crate::geom::Point;

/// The attributes of one element, decoded.
pub(crate) struct Attrs(pub(crate) Vec<(String, String)>);

impl Attrs {
    pub(crate) fn parse(e: &BytesStart) -> Result<Attrs, String> {
        let mut out = Vec::new();
        for a in e.attributes() {
            let a = a.map_err(|err| format!("bad attribute in <{}>: {err}", tag_name(e)))?;
            let key = String::from_utf8_lossy(a.key.as_ref()).into_owned();
            let value = a
                .unescape_value()
                .map_err(|err| format!("bad value of attribute {key:?} in <{}>: {err}", tag_name(e)))?
                .into_owned();
            out.push((key, value));
        }
        Ok(Attrs(out))
    }

    pub(crate) fn get(&self, key: &str) -> Option<&str> {
        self.0.iter().find(|(k, _)| k == key).map(|(_, v)| v.as_str())
    }

    pub(crate) fn req(&self, key: &str, elem: &str) -> Result<&str, String> {
        self.get(key).ok_or_else(|| format!("<{elem}> lacks the {key:?} attribute"))
    }

    pub(crate) fn f64_or(&self, key: &str, default: f64, elem: &str) -> Result<f64, String> {
        match self.get(key) {
            None => Ok(default),
            Some(v) => parse_f64(v).ok_or_else(|| format!("<{elem}> has non-numeric {key}={v:?}")),
        }
    }

    pub(crate) fn f64_req(&self, key: &str, elem: &str) -> Result<f64, String> {
        let v = self.req(key, elem)?;
        parse_f64(v).ok_or_else(|| format!("<{elem}> has non-numeric {key}={v:?}"))
    }
}

pub(super) fn tag_name(e: &BytesStart) -> String {
    String::from_utf8_lossy(e.name().as_ref()).into_owned()
}

pub(super) fn parse_f64(s: &str) -> Option<f64> {
    let v: f64 = s.trim().parse().ok()?;
    v.is_finite().then_some(v)
}

/// Parses a SUMO shape `"x,y x,y"` (or `x,y,z`).
pub(super) fn parse_shape(s: &str) -> Option<Vec<Point>> {
    let mut out = Vec::new();
    for tok in s.split_whitespace() {
        let mut it = tok.split(',');
        let x = parse_f64(it.next()?)?;
        let y = parse_f64(it.next()?)?;
        let z = match it.next() {
            Some(z) => parse_f64(z)?,
            None => 0.0,
        };
        if it.next().is_some() {
            return None;
        }
        out.push(Point { x, y, z });
    }
    Some(out)
}

pub(super) fn parse_pair(s: &str) -> Option<[f64; 2]> {
    let mut it = s.split(',');
    let a = parse_f64(it.next()?)?;
    let b = parse_f64(it.next()?)?;
    it.next().is_none().then_some([a, b])
}

/// Opens a (possibly gzipped) XML file for streaming; `.gz` files are decoded as they
/// are read (flate2). A `.gz` file without the gzip magic number is refused here; damage
/// later in the stream surfaces as a read error naming the file ([`xml_err`]).
pub(crate) fn open_xml(path: &Path) -> Result<Box<dyn BufRead>, NetError> {
    let f = File::open(path).map_err(|source| NetError::Io { path: path.to_path_buf(), source })?;
    let mut file = BufReader::with_capacity(1 << 16, f);
    let is_gz = path.extension().is_some_and(|e| e.eq_ignore_ascii_case("gz"));
    if !is_gz {
        return Ok(Box::new(file));
    }
    let head = file.fill_buf().map_err(|source| NetError::Io { path: path.to_path_buf(), source })?;
    if !head.starts_with(&[0x1f, 0x8b]) {
        return Err(NetError::Gzip { path: path.to_path_buf(), message: "not a gzip file".into() });
    }
    Ok(Box::new(BufReader::with_capacity(1 << 16, MultiGzDecoder::new(file))))
}

/// A reader error: reading or decompressing failed ([`NetError::Gzip`] for a damaged
/// `.gz` stream), or the XML is malformed.
pub(super) fn xml_err(path: &Path, reader: &Reader<Box<dyn BufRead>>, e: quick_xml::Error) -> NetError {
    let position = reader.error_position();
    let is_gz = path.extension().is_some_and(|e| e.eq_ignore_ascii_case("gz"));
    match e {
        quick_xml::Error::Io(io) if is_gz => NetError::Gzip {
            path: path.to_path_buf(),
            message: format!("{io} (near byte {position} of the decompressed stream)"),
        },
        e => NetError::Xml { path: path.to_path_buf(), position, message: e.to_string() },
    }
}

pub(super) fn invalid(path: &Path, position: u64, message: impl Into<String>) -> NetError {
    NetError::Invalid { path: path.to_path_buf(), position, message: message.into() }
}

#[cfg(test)]
mod tests {
    use super::*;

    use std::io::{Read, Write};

    use flate2::write::GzEncoder;
    use flate2::Compression;

    fn read_all(path: &Path) -> Result<String, NetError> {
        let mut s = String::new();
        open_xml(path)?
            .read_to_string(&mut s)
            .map_err(|source| NetError::Io { path: path.into(), source })?;
        Ok(s)
    }

    #[test]
    fn gzipped_files_are_decoded_and_bad_ones_named() {
        let dir = tempfile::tempdir().unwrap();
        let text = "<net><edge id=\"a\"/></net>\n".repeat(1000);
        let mut gz = GzEncoder::new(Vec::new(), Compression::default());
        gz.write_all(text.as_bytes()).unwrap();
        let gz = gz.finish().unwrap();
        let (plain, packed) = (dir.path().join("n.net.xml"), dir.path().join("n.net.xml.GZ"));
        std::fs::write(&plain, &text).unwrap();
        std::fs::write(&packed, &gz).unwrap();
        assert_eq!(read_all(&plain).unwrap(), text);
        assert_eq!(read_all(&packed).unwrap(), text);

        let fake = dir.path().join("fake.net.xml.gz");
        std::fs::write(&fake, b"not gzip").unwrap();
        let err = read_all(&fake).unwrap_err();
        assert!(matches!(err, NetError::Gzip { .. }) && err.to_string().contains("fake.net.xml.gz"), "{err}");
        let err = read_all(&dir.path().join("nope.net.xml.gz")).unwrap_err();
        assert!(matches!(err, NetError::Io { .. }) && err.to_string().contains("nope.net.xml.gz"), "{err}");

        // A stream cut short fails while reading, naming the file.
        let cut = dir.path().join("cut.net.xml.gz");
        std::fs::write(&cut, &gz[..gz.len() / 2]).unwrap();
        let mut reader = Reader::from_reader(open_xml(&cut).unwrap());
        let mut buf = Vec::new();
        let err = loop {
            match reader.read_event_into(&mut buf) {
                Ok(quick_xml::events::Event::Eof) => panic!("a truncated stream read to its end"),
                Ok(_) => buf.clear(),
                Err(e) => break xml_err(&cut, &reader, e),
            }
        };
        assert!(matches!(err, NetError::Gzip { .. }) && err.to_string().contains("cut.net.xml.gz"), "{err}");
    }

    #[test]
    fn shapes() {
        assert_eq!(parse_shape("1,2 3,4").unwrap().len(), 2);
        assert_eq!(parse_shape("1,2,5").unwrap()[0].z, 5.0);
        assert!(parse_shape("1,2 x,4").is_none());
    }
}
