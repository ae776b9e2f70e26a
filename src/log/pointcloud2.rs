//! Decoding of point clouds as real fleets record them: ROS 2 `sensor_msgs/msg/PointCloud2`
//! in CDR, and Foxglove's `foxglove.PointCloud`, both with the field layout read from each
//! message (offsets, datatypes, stride) rather than assumed.
//!
//! Both decoders produce a [`Sweep`]: x, y, z as f32 and, where the message has an
//! `intensity` (or `reflectivity`) field, intensity scaled to [0, 1].

use super::cdr::{Cdr, CdrError, CdrWriter};
use super::Sweep;

/// A decoded point cloud and the frame its points are in (`header.frame_id`, or
/// `foxglove.PointCloud.frame_id`; empty where the message leaves it unset).
#[derive(Clone, Debug, PartialEq)]
pub struct FramedSweep {
    pub sweep: Sweep,
    pub frame_id: String,
}

/// What can be wrong with a point-cloud message. Offsets are within the message.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CloudError {
    #[error(transparent)]
    Cdr(#[from] CdrError),
    #[error("point cloud has no `{0}` field")]
    MissingField(&'static str),
    #[error("field `{name}` has unsupported datatype {datatype}")]
    Datatype { name: String, datatype: u8 },
    #[error("field `{name}` at offset {offset} does not fit in a point of {stride} bytes")]
    FieldOutOfPoint { name: String, offset: u32, stride: u32 },
    #[error("point data holds {len} bytes, fewer than {points} points of {stride} bytes")]
    ShortData { len: usize, points: u64, stride: u32 },
    #[error("protobuf: {0}")]
    Protobuf(String),
    /// The decoded points would not fit in what the caller allows (see [`decode_pointcloud2_within`]).
    #[error("{0}")]
    OverBudget(String),
}

/// Asked, before a cloud's points are allocated, for room for this many bytes of decoded
/// sweep; an `Err` refuses the cloud with that message.
pub type Room<'a> = &'a dyn Fn(u64) -> Result<(), String>;

/// Room for anything.
fn unlimited(_: u64) -> Result<(), String> {
    Ok(())
}

/// What one decoded point takes in a [`Sweep`].
fn decoded_point_bytes(intensity: bool) -> u64 {
    (std::mem::size_of::<[f32; 3]>() + if intensity { std::mem::size_of::<f32>() } else { 0 }) as u64
}

/// Numeric types shared by the two formats (ROS `PointField` datatype numbering).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Numeric {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Numeric {
    fn from_ros(datatype: u8) -> Option<Numeric> {
        Some(match datatype {
            1 => Numeric::I8,
            2 => Numeric::U8,
            3 => Numeric::I16,
            4 => Numeric::U16,
            5 => Numeric::I32,
            6 => Numeric::U32,
            7 => Numeric::F32,
            8 => Numeric::F64,
            _ => return None,
        })
    }

    fn from_foxglove(t: i32) -> Option<Numeric> {
        // foxglove.PackedElementField.NumericType: UINT8=1, INT8=2, UINT16=3, INT16=4,
        // UINT32=5, INT32=6, FLOAT32=7, FLOAT64=8.
        Some(match t {
            1 => Numeric::U8,
            2 => Numeric::I8,
            3 => Numeric::U16,
            4 => Numeric::I16,
            5 => Numeric::U32,
            6 => Numeric::I32,
            7 => Numeric::F32,
            8 => Numeric::F64,
            _ => return None,
        })
    }

    fn size(self) -> u32 {
        match self {
            Numeric::I8 | Numeric::U8 => 1,
            Numeric::I16 | Numeric::U16 => 2,
            Numeric::I32 | Numeric::U32 | Numeric::F32 => 4,
            Numeric::F64 => 8,
        }
    }

    /// The largest value of an integer type, used to scale integer intensities to [0, 1].
    fn full_scale(self) -> f32 {
        match self {
            Numeric::U8 => 255.0,
            Numeric::I8 => 127.0,
            Numeric::U16 => 65535.0,
            Numeric::I16 => 32767.0,
            Numeric::U32 => u32::MAX as f32,
            Numeric::I32 => i32::MAX as f32,
            Numeric::F32 | Numeric::F64 => 1.0,
        }
    }
}

#[derive(Clone, Copy, Debug)]
struct FieldLayout {
    offset: usize,
    ty: Numeric,
}

impl FieldLayout {
    #[inline]
    fn read(&self, point: &[u8], big_endian: bool) -> f32 {
        let b = &point[self.offset..self.offset + self.ty.size() as usize];
        macro_rules! num {
            ($t:ty, $n:literal) => {{
                let mut a = [0u8; $n];
                a.copy_from_slice(b);
                (if big_endian { <$t>::from_be_bytes(a) } else { <$t>::from_le_bytes(a) }) as f32
            }};
        }
        match self.ty {
            Numeric::I8 => b[0] as i8 as f32,
            Numeric::U8 => b[0] as f32,
            Numeric::I16 => num!(i16, 2),
            Numeric::U16 => num!(u16, 2),
            Numeric::I32 => num!(i32, 4),
            Numeric::U32 => num!(u32, 4),
            Numeric::F32 => num!(f32, 4),
            Numeric::F64 => num!(f64, 8),
        }
    }
}

/// The layout of x, y, z and (optionally) intensity within one point.
struct PointLayout {
    stride: usize,
    xyz: [FieldLayout; 3],
    intensity: Option<FieldLayout>,
    big_endian: bool,
}

impl PointLayout {
    fn from_fields<'a>(
        fields: impl Iterator<Item = (&'a str, u32, Option<Numeric>, u8)>,
        stride: u32,
        big_endian: bool,
    ) -> Result<PointLayout, CloudError> {
        let mut found: [Option<FieldLayout>; 4] = [None; 4];
        for (name, offset, ty, raw_type) in fields {
            let slot = match name {
                "x" => 0,
                "y" => 1,
                "z" => 2,
                "intensity" | "reflectivity" if found[3].is_none() => 3,
                _ => continue,
            };
            let ty = ty.ok_or_else(|| CloudError::Datatype { name: name.to_string(), datatype: raw_type })?;
            if u64::from(offset) + u64::from(ty.size()) > u64::from(stride) {
                return Err(CloudError::FieldOutOfPoint { name: name.to_string(), offset, stride });
            }
            found[slot] = Some(FieldLayout { offset: offset as usize, ty });
        }
        let x = found[0].ok_or(CloudError::MissingField("x"))?;
        let y = found[1].ok_or(CloudError::MissingField("y"))?;
        let z = found[2].ok_or(CloudError::MissingField("z"))?;
        Ok(PointLayout { stride: stride as usize, xyz: [x, y, z], intensity: found[3], big_endian })
    }

    fn decode(&self, data: &[u8], points: usize, time: u64) -> Sweep {
        let mut out = Vec::with_capacity(points);
        let mut intensity = self.intensity.map(|_| Vec::with_capacity(points));
        let scale = self.intensity.map_or(1.0, |f| f.ty.full_scale());
        for point in data.chunks_exact(self.stride).take(points) {
            let p = [
                self.xyz[0].read(point, self.big_endian),
                self.xyz[1].read(point, self.big_endian),
                self.xyz[2].read(point, self.big_endian),
            ];
            // Real drivers mark missing returns with NaN; they are not points.
            if !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()) {
                continue;
            }
            out.push(p);
            if let (Some(f), Some(v)) = (self.intensity, intensity.as_mut()) {
                v.push((f.read(point, self.big_endian) / scale).clamp(0.0, 1.0));
            }
        }
        Sweep { time, points: out, intensity }
    }
}

/// Decodes a ROS 2 `sensor_msgs/msg/PointCloud2` message in CDR.
pub fn decode_pointcloud2(message: &[u8], log_time: u64) -> Result<Sweep, CloudError> {
    decode_pointcloud2_within(message, log_time, &unlimited).map(|c| c.sweep)
}

/// [`decode_pointcloud2`], asking `room` for the decoded size before allocating it (the
/// point count is checked against the data's bytes first), and keeping the frame. The
/// sweep's time is `header.stamp` (when the sensor took it, the time its pose is looked up
/// at), or the log time where the stamp is unset.
pub fn decode_pointcloud2_within(
    message: &[u8],
    log_time: u64,
    room: Room<'_>,
) -> Result<FramedSweep, CloudError> {
    let mut c = Cdr::new(message)?;
    let time = c.time("header.stamp")?.unwrap_or(log_time);
    let frame_id = c.string("header.frame_id")?.to_string();
    let height = c.u32("height")?;
    let width = c.u32("width")?;
    // A PointField is at least a 5-byte name, an offset, a datatype and a count.
    let n_fields = c.sequence("fields", 16)?;
    let mut fields = Vec::new();
    for _ in 0..n_fields {
        let name = c.string("field name")?;
        let offset = c.u32("field offset")?;
        let datatype = c.u8("field datatype")?;
        let _count = c.u32("field count")?;
        fields.push((name, offset, Numeric::from_ros(datatype), datatype));
    }
    let big_endian = c.u8("is_bigendian")? != 0;
    let point_step = c.u32("point_step")?;
    let _row_step = c.u32("row_step")?;
    let data_len = c.u32("data")? as usize;
    let data = c.take(data_len, 1, "data")?;
    let layout = PointLayout::from_fields(fields.into_iter(), point_step, big_endian)?;
    let points = u64::from(height) * u64::from(width);
    check_data(data.len(), points, point_step)?;
    room(points.saturating_mul(decoded_point_bytes(layout.intensity.is_some())))
        .map_err(CloudError::OverBudget)?;
    Ok(FramedSweep { sweep: layout.decode(data, points as usize, time), frame_id })
}

/// Decodes a `foxglove.PointCloud` message (protobuf), reading its field list.
pub fn decode_foxglove_pointcloud(message: &[u8], log_time: u64) -> Result<Sweep, CloudError> {
    decode_foxglove_pointcloud_within(message, log_time, &unlimited).map(|c| c.sweep)
}

/// [`decode_foxglove_pointcloud`], asking `room` for the decoded size before allocating it,
/// and keeping the frame.
pub fn decode_foxglove_pointcloud_within(
    message: &[u8],
    log_time: u64,
    room: Room<'_>,
) -> Result<FramedSweep, CloudError> {
    use prost::Message;
    let cloud =
        foxglove::messages::PointCloud::decode(message).map_err(|e| CloudError::Protobuf(e.to_string()))?;
    let fields = cloud
        .fields
        .iter()
        .map(|f| (f.name.as_str(), f.offset, Numeric::from_foxglove(f.r#type), f.r#type as u8));
    let layout = PointLayout::from_fields(fields, cloud.point_stride, false)?;
    if cloud.point_stride == 0 {
        return Err(CloudError::FieldOutOfPoint { name: "x".into(), offset: 0, stride: 0 });
    }
    let points = (cloud.data.len() / cloud.point_stride as usize) as u64;
    room(points.saturating_mul(decoded_point_bytes(layout.intensity.is_some())))
        .map_err(CloudError::OverBudget)?;
    let time = cloud.timestamp.map_or(log_time, |t| u64::from(t.sec()) * 1_000_000_000 + u64::from(t.nsec()));
    Ok(FramedSweep { sweep: layout.decode(&cloud.data, points as usize, time), frame_id: cloud.frame_id })
}

fn check_data(len: usize, points: u64, stride: u32) -> Result<(), CloudError> {
    if stride == 0 && points > 0 {
        return Err(CloudError::FieldOutOfPoint { name: "x".into(), offset: 0, stride });
    }
    if (len as u64) < points.saturating_mul(u64::from(stride)) {
        return Err(CloudError::ShortData { len, points, stride });
    }
    Ok(())
}

/// Encodes a sweep as ROS 2 PointCloud2 CDR (x, y, z, intensity as f32). Used by tests and
/// by anyone who wants to feed the reader ROS-shaped data.
pub fn encode_pointcloud2(sweep: &Sweep, frame_id: &str) -> Vec<u8> {
    let mut w = CdrWriter::default();
    w.time(sweep.time);
    w.string(frame_id);
    w.u32(1);
    w.u32(sweep.points.len() as u32);
    w.u32(4);
    for (i, name) in ["x", "y", "z", "intensity"].iter().enumerate() {
        w.string(name);
        w.u32(4 * i as u32);
        w.u8(7);
        w.u32(1);
    }
    w.u8(0); // little endian
    w.u32(16);
    w.u32(16 * sweep.points.len() as u32);
    w.u32(16 * sweep.points.len() as u32);
    for (i, p) in sweep.points.iter().enumerate() {
        for v in p {
            w.bytes(&v.to_le_bytes());
        }
        let inten = sweep.intensity.as_ref().map_or(0.0, |v| v[i]);
        w.bytes(&inten.to_le_bytes());
    }
    w.u8(1); // is_dense
    w.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sweep() -> Sweep {
        Sweep {
            time: 1_700_000_000_100_000_000,
            points: vec![[1.0, 2.0, 3.0], [-4.5, 0.25, -1.0]],
            intensity: Some(vec![0.5, 1.0]),
        }
    }

    #[test]
    fn pointcloud2_round_trip() {
        let s = sweep();
        let bytes = encode_pointcloud2(&s, "lidar");
        let back = decode_pointcloud2_within(&bytes, 0, &unlimited).unwrap();
        assert_eq!(back, FramedSweep { sweep: s, frame_id: "lidar".into() });
    }

    #[test]
    fn truncated_pointcloud2_is_an_error_at_every_cut() {
        let bytes = encode_pointcloud2(&sweep(), "lidar");
        for cut in 0..bytes.len() - 1 {
            assert!(decode_pointcloud2(&bytes[..cut], 0).is_err(), "cut at {cut} decoded");
        }
    }

    #[test]
    fn garbage_never_panics() {
        let mut state = 12345u64;
        for len in 0..400 {
            let bytes: Vec<u8> = (0..len)
                .map(|_| {
                    state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    (state >> 56) as u8
                })
                .collect();
            let _ = decode_pointcloud2(&bytes, 0);
            let _ = decode_foxglove_pointcloud(&bytes, 0);
        }
    }
}
