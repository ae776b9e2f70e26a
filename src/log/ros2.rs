//! ROS 2 pose messages in CDR: `tf2_msgs/msg/TFMessage` (on `/tf` and `/tf_static`) and
//! `nav_msgs/msg/Odometry`. Each becomes edges of the frame tree ([`super::tf`]).

use super::cdr::{Cdr, CdrError, CdrWriter};
use super::Nanos;
use crate::geom::Pose3;

/// One `geometry_msgs/msg/TransformStamped`: `parent_from_child` at `time`.
#[derive(Clone, Debug, PartialEq)]
pub struct StampedTransform {
    /// `header.stamp`, or the message's log time where the stamp is unset.
    pub time: Nanos,
    pub parent: String,
    pub child: String,
    pub parent_from_child: Pose3,
}

fn pose(c: &mut Cdr<'_>, what: &'static str) -> Result<Pose3, CdrError> {
    let mut t = [0.0; 3];
    for v in &mut t {
        *v = c.f64(what)?;
    }
    let mut q = [0.0; 4];
    for v in &mut q {
        *v = c.f64(what)?;
    }
    Ok(Pose3 { translation: t, rotation: q })
}

/// Decodes a `tf2_msgs/msg/TransformStamped[]` message (`tf2_msgs/msg/TFMessage`).
pub fn decode_tf_message(message: &[u8], log_time: Nanos) -> Result<Vec<StampedTransform>, CdrError> {
    let mut c = Cdr::new(message)?;
    // A TransformStamped is at least a stamp, two strings and seven f64s.
    let n = c.sequence("transforms", 8 + 5 + 5 + 56)?;
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let time = c.time("header.stamp")?.unwrap_or(log_time);
        let parent = c.string("header.frame_id")?.to_string();
        let child = c.string("child_frame_id")?.to_string();
        let parent_from_child = pose(&mut c, "transform")?;
        out.push(StampedTransform { time, parent, child, parent_from_child });
    }
    Ok(out)
}

/// Decodes the pose of a `nav_msgs/msg/Odometry` (`header.frame_id` <- `child_frame_id`);
/// the covariance and twist that follow are not read.
pub fn decode_odometry(message: &[u8], log_time: Nanos) -> Result<StampedTransform, CdrError> {
    let mut c = Cdr::new(message)?;
    let time = c.time("header.stamp")?.unwrap_or(log_time);
    let parent = c.string("header.frame_id")?.to_string();
    let child = c.string("child_frame_id")?.to_string();
    let parent_from_child = pose(&mut c, "pose.pose")?;
    Ok(StampedTransform { time, parent, child, parent_from_child })
}

/// Encodes a `tf2_msgs/msg/TFMessage` (for tests; real ones come from ROS 2 recorders).
pub fn encode_tf_message(transforms: &[StampedTransform]) -> Vec<u8> {
    let mut w = CdrWriter::default();
    w.u32(transforms.len() as u32);
    for t in transforms {
        w.time(t.time);
        w.string(&t.parent);
        w.string(&t.child);
        for v in t.parent_from_child.translation.iter().chain(&t.parent_from_child.rotation) {
            w.f64(*v);
        }
    }
    w.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn transforms() -> Vec<StampedTransform> {
        vec![
            StampedTransform {
                time: 1_700_000_000_000_000_000,
                parent: "map".into(),
                child: "odom".into(),
                parent_from_child: Pose3::from_xyz_yaw(1.0, 2.0, 0.0, 0.5),
            },
            StampedTransform {
                time: 1_700_000_000_050_000_000,
                parent: "odom".into(),
                child: "base_link".into(),
                parent_from_child: Pose3::from_xyz_yaw(-3.0, 0.25, 0.1, -1.0),
            },
        ]
    }

    #[test]
    fn tf_messages_round_trip() {
        let t = transforms();
        assert_eq!(decode_tf_message(&encode_tf_message(&t), 0).unwrap(), t);
    }

    #[test]
    fn a_truncated_tf_message_is_an_error_at_every_cut() {
        let bytes = encode_tf_message(&transforms());
        for cut in 0..bytes.len() {
            assert!(decode_tf_message(&bytes[..cut], 0).is_err(), "cut at {cut} decoded");
        }
    }

    #[test]
    fn odometry_is_read_up_to_its_pose() {
        // header, child_frame_id, pose (7 f64), then covariance (36 f64) and a twist.
        let mut w = CdrWriter::default();
        w.time(5_000_000_000);
        w.string("odom");
        w.string("base_link");
        for v in [1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0] {
            w.f64(v);
        }
        for _ in 0..36 + 6 + 36 {
            w.f64(0.0);
        }
        let odom = decode_odometry(&w.finish(), 0).unwrap();
        assert_eq!(odom.time, 5_000_000_000);
        assert_eq!((odom.parent.as_str(), odom.child.as_str()), ("odom", "base_link"));
        assert_eq!(odom.parent_from_child.translation, [1.0, 2.0, 3.0]);
    }
}
