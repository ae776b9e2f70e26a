//! Small 2-D/3-D geometry shared by every pipeline stage: points, poses, polygons.
//!
//! Everything is in metres and radians. The map frame is a local east-north-up plane
//! (SUMO's network coordinates); yaw is counter-clockwise from +x.

use serde::{Deserialize, Serialize};

/// A point in the plane or in space. `z` is 0 for planar geometry.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Point {
    pub x: f64,
    pub y: f64,
    #[serde(default)]
    pub z: f64,
}

impl Point {
    pub const fn new(x: f64, y: f64) -> Point {
        Point { x, y, z: 0.0 }
    }

    pub fn dist(self, other: Point) -> f64 {
        ((self.x - other.x).powi(2) + (self.y - other.y).powi(2)).sqrt()
    }
}

impl std::ops::Sub for Point {
    type Output = Point;

    fn sub(self, other: Point) -> Point {
        Point::new(self.x - other.x, self.y - other.y)
    }
}

/// A planar pose: position plus heading.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Pose2 {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

impl Pose2 {
    /// Transforms a point given in this pose's frame into the parent frame.
    pub fn apply(&self, p: Point) -> Point {
        let (s, c) = self.yaw.sin_cos();
        Point { x: self.x + c * p.x - s * p.y, y: self.y + s * p.x + c * p.y, z: p.z }
    }

    /// Transforms a point given in the parent frame into this pose's frame.
    pub fn inverse_apply(&self, p: Point) -> Point {
        self.inverse_transform()(p)
    }

    /// [`Pose2::inverse_apply`] with the sine and cosine taken once, for many points.
    pub fn inverse_transform(&self) -> impl Fn(Point) -> Point {
        let (s, c) = self.yaw.sin_cos();
        let (x, y) = (self.x, self.y);
        move |p: Point| {
            let (dx, dy) = (p.x - x, p.y - y);
            Point { x: c * dx + s * dy, y: -s * dx + c * dy, z: p.z }
        }
    }
}

/// A rigid 3-D transform: translation plus unit quaternion `[x, y, z, w]`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pose3 {
    pub translation: [f64; 3],
    pub rotation: [f64; 4],
}

impl Default for Pose3 {
    fn default() -> Pose3 {
        Pose3 { translation: [0.0; 3], rotation: [0.0, 0.0, 0.0, 1.0] }
    }
}

impl Pose3 {
    pub fn from_xyz_yaw(x: f64, y: f64, z: f64, yaw: f64) -> Pose3 {
        Pose3 { translation: [x, y, z], rotation: yaw_to_quaternion(yaw) }
    }

    /// The heading of the transform's x axis projected on the ground plane.
    pub fn yaw(&self) -> f64 {
        quaternion_to_yaw(self.rotation)
    }

    pub fn to_pose2(&self) -> Pose2 {
        Pose2 { x: self.translation[0], y: self.translation[1], yaw: self.yaw() }
    }

    /// Rotates then translates `p` (child frame -> parent frame).
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let r = rotate(self.rotation, p);
        [r[0] + self.translation[0], r[1] + self.translation[1], r[2] + self.translation[2]]
    }

    /// `self * other`: first `other`, then `self`.
    pub fn compose(&self, other: &Pose3) -> Pose3 {
        Pose3 {
            translation: self.apply(other.translation),
            rotation: quaternion_mul(self.rotation, other.rotation),
        }
    }

    /// The transform as a 3 x 4 matrix `[R | t]`, for applying it to many points.
    pub fn matrix(&self) -> [[f64; 4]; 3] {
        let [x, y, z, w] = self.rotation;
        let t = self.translation;
        [
            [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w), t[0]],
            [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w), t[1]],
            [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y), t[2]],
        ]
    }

    /// The same transform with its quaternion scaled to unit length (recorders round
    /// them); the identity rotation for a zero or non-finite one.
    pub fn normalized(&self) -> Pose3 {
        let n = self.rotation.iter().map(|v| v * v).sum::<f64>().sqrt();
        let rotation =
            if n.is_finite() && n > 1e-9 { self.rotation.map(|v| v / n) } else { [0.0, 0.0, 0.0, 1.0] };
        Pose3 { translation: self.translation, rotation }
    }

    /// The transform a fraction `f` of the way from `self` to `other`: translation
    /// interpolated linearly, rotation along the shorter great arc (slerp).
    pub fn interpolate(&self, other: &Pose3, f: f64) -> Pose3 {
        let lerp = |a: f64, b: f64| a + (b - a) * f;
        let t = [0, 1, 2].map(|i| lerp(self.translation[i], other.translation[i]));
        let a = self.rotation;
        let mut b = other.rotation;
        let mut dot: f64 = (0..4).map(|i| a[i] * b[i]).sum();
        if dot < 0.0 {
            b = b.map(|v| -v);
            dot = -dot;
        }
        let rotation = if dot > 0.9995 {
            // Nearly the same rotation: the linear blend, normalised, is exact enough.
            [0, 1, 2, 3].map(|i| lerp(a[i], b[i]))
        } else {
            let theta = dot.clamp(-1.0, 1.0).acos();
            let (wa, wb) = (((1.0 - f) * theta).sin() / theta.sin(), (f * theta).sin() / theta.sin());
            [0, 1, 2, 3].map(|i| wa * a[i] + wb * b[i])
        };
        Pose3 { translation: t, rotation }.normalized()
    }

    pub fn inverse(&self) -> Pose3 {
        let [x, y, z, w] = self.rotation;
        let conj = [-x, -y, -z, w];
        let t = rotate(conj, self.translation);
        Pose3 { translation: [-t[0], -t[1], -t[2]], rotation: conj }
    }
}

pub fn yaw_to_quaternion(yaw: f64) -> [f64; 4] {
    let (s, c) = (yaw / 2.0).sin_cos();
    [0.0, 0.0, s, c]
}

pub fn quaternion_to_yaw(q: [f64; 4]) -> f64 {
    let [x, y, z, w] = q;
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

fn quaternion_mul(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    let [ax, ay, az, aw] = a;
    let [bx, by, bz, bw] = b;
    [
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ]
}

fn rotate(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
    let [x, y, z, w] = q;
    // v' = v + 2w (q x v) + 2 q x (q x v)
    let (qx, qy, qz) = (x, y, z);
    let cx = qy * v[2] - qz * v[1];
    let cy = qz * v[0] - qx * v[2];
    let cz = qx * v[1] - qy * v[0];
    let ccx = qy * cz - qz * cy;
    let ccy = qz * cx - qx * cz;
    let ccz = qx * cy - qy * cx;
    [v[0] + 2.0 * (w * cx + ccx), v[1] + 2.0 * (w * cy + ccy), v[2] + 2.0 * (w * cz + ccz)]
}

/// Wraps an angle to (-pi, pi].
pub fn wrap_angle(a: f64) -> f64 {
    let mut a = a % std::f64::consts::TAU;
    if a <= -std::f64::consts::PI {
        a += std::f64::consts::TAU;
    } else if a > std::f64::consts::PI {
        a -= std::f64::consts::TAU;
    }
    a
}

/// Signed area of a simple polygon (positive when counter-clockwise).
pub fn polygon_area(poly: &[Point]) -> f64 {
    let n = poly.len();
    if n < 3 {
        return 0.0;
    }
    let mut s = 0.0;
    for i in 0..n {
        let (a, b) = (poly[i], poly[(i + 1) % n]);
        s += a.x * b.y - b.x * a.y;
    }
    s / 2.0
}

/// Even-odd point-in-polygon test.
pub fn point_in_polygon(p: Point, poly: &[Point]) -> bool {
    let mut inside = false;
    let n = poly.len();
    let mut j = n.wrapping_sub(1);
    for i in 0..n {
        let (a, b) = (poly[i], poly[j]);
        if (a.y > p.y) != (b.y > p.y) && p.x < (b.x - a.x) * (p.y - a.y) / (b.y - a.y) + a.x {
            inside = !inside;
        }
        j = i;
    }
    inside
}

/// Axis-aligned bounding box of a point set, as `(min, max)`.
pub fn bounds(points: &[Point]) -> Option<(Point, Point)> {
    let first = points.first()?;
    let mut lo = *first;
    let mut hi = *first;
    for p in points {
        lo.x = lo.x.min(p.x);
        lo.y = lo.y.min(p.y);
        hi.x = hi.x.max(p.x);
        hi.y = hi.y.max(p.y);
    }
    Some((lo, hi))
}

/// Distance from `p` to the polyline, and the arc length and signed lateral offset
/// (positive to the left of the direction of travel) of its projection.
pub fn project_on_polyline(p: Point, line: &[Point]) -> Option<Projection> {
    let mut best: Option<Projection> = None;
    let mut s0 = 0.0;
    for w in line.windows(2) {
        let (a, b) = (w[0], w[1]);
        let d = b - a;
        let len2 = d.x * d.x + d.y * d.y;
        let len = len2.sqrt();
        let t =
            if len2 > 0.0 { (((p.x - a.x) * d.x + (p.y - a.y) * d.y) / len2).clamp(0.0, 1.0) } else { 0.0 };
        let q = Point::new(a.x + t * d.x, a.y + t * d.y);
        let dist = p.dist(q);
        if best.is_none_or(|b| dist < b.distance) {
            let cross = d.x * (p.y - a.y) - d.y * (p.x - a.x);
            let lateral = if len > 0.0 { cross / len } else { 0.0 };
            best = Some(Projection {
                distance: dist,
                arc_length: s0 + t * len,
                lateral,
                heading: d.y.atan2(d.x),
            });
        }
        s0 += len;
    }
    best
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Projection {
    pub distance: f64,
    pub arc_length: f64,
    pub lateral: f64,
    pub heading: f64,
}

pub fn polyline_length(line: &[Point]) -> f64 {
    line.windows(2).map(|w| w[0].dist(w[1])).sum()
}

/// The part of segment `a`-`b` inside the rectangle `x` x `y` (each `(min, max)`), as the
/// range `(t0, t1)` of the segment's parameter (0 at `a`, 1 at `b`); `None` when it misses
/// the rectangle or a coordinate is not finite (Liang-Barsky).
pub fn clip_segment(a: Point, b: Point, x: (f64, f64), y: (f64, f64)) -> Option<(f64, f64)> {
    if ![a.x, a.y, b.x, b.y].iter().all(|v| v.is_finite()) {
        return None;
    }
    let (dx, dy) = (b.x - a.x, b.y - a.y);
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in [(-dx, a.x - x.0), (dx, x.1 - a.x), (-dy, a.y - y.0), (dy, y.1 - a.y)] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let t = q / p;
            if p < 0.0 {
                t0 = t0.max(t);
            } else {
                t1 = t1.min(t);
            }
        }
    }
    (t0 <= t1).then_some((t0, t1))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose3_round_trip() {
        let a = Pose3::from_xyz_yaw(3.0, -2.0, 1.0, 0.7);
        let b = Pose3::from_xyz_yaw(1.0, 0.5, 0.2, -1.2);
        let p = [0.3, 4.0, -1.0];
        let ab = a.compose(&b);
        let direct = a.apply(b.apply(p));
        let composed = ab.apply(p);
        for i in 0..3 {
            assert!((direct[i] - composed[i]).abs() < 1e-12);
        }
        let back = ab.inverse().apply(composed);
        for i in 0..3 {
            assert!((back[i] - p[i]).abs() < 1e-12);
        }
        assert!((ab.yaw() - (0.7 - 1.2)).abs() < 1e-12);
    }

    #[test]
    fn the_matrix_applies_the_pose() {
        // A rotation with roll and pitch, not only yaw.
        let q = [0.1f64, -0.2, 0.3, 0.9];
        let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        let pose = Pose3 { translation: [4.0, -3.0, 1.5], rotation: q.map(|v| v / n) };
        let m = pose.matrix();
        for p in [[0.3, 4.0, -1.0], [-20.0, 7.5, 0.25], [0.0, 0.0, 0.0]] {
            let want = pose.apply(p);
            for (i, row) in m.iter().enumerate() {
                let got = row[0] * p[0] + row[1] * p[1] + row[2] * p[2] + row[3];
                assert!((got - want[i]).abs() < 1e-12, "{got} vs {}", want[i]);
            }
        }
    }

    #[test]
    fn pose2_matches_pose3() {
        let p2 = Pose2 { x: 1.0, y: 2.0, yaw: 2.5 };
        let p3 = Pose3::from_xyz_yaw(1.0, 2.0, 0.0, 2.5);
        let a = p2.apply(Point::new(3.0, -1.0));
        let b = p3.apply([3.0, -1.0, 0.0]);
        assert!((a.x - b[0]).abs() < 1e-12 && (a.y - b[1]).abs() < 1e-12);
        let back = p2.inverse_apply(a);
        assert!((back.x - 3.0).abs() < 1e-12 && (back.y + 1.0).abs() < 1e-12);
    }

    #[test]
    fn polygon_tests() {
        let sq = [Point::new(0.0, 0.0), Point::new(2.0, 0.0), Point::new(2.0, 2.0), Point::new(0.0, 2.0)];
        assert_eq!(polygon_area(&sq), 4.0);
        assert!(point_in_polygon(Point::new(1.0, 1.0), &sq));
        assert!(!point_in_polygon(Point::new(3.0, 1.0), &sq));
        let pr =
            project_on_polyline(Point::new(1.0, 1.0), &[Point::new(0.0, 0.0), Point::new(4.0, 0.0)]).unwrap();
        assert_eq!(pr.arc_length, 1.0);
        assert_eq!(pr.lateral, 1.0);
        assert_eq!(wrap_angle(3.0 * std::f64::consts::PI), std::f64::consts::PI);
    }

    #[test]
    fn clip_segment_keeps_the_inside_part() {
        let (x, y) = ((0.0, 10.0), (0.0, 10.0));
        let p = |x, y| Point::new(x, y);
        assert_eq!(clip_segment(p(-10.0, 5.0), p(20.0, 5.0), x, y), Some((1.0 / 3.0, 2.0 / 3.0)));
        assert_eq!(clip_segment(p(1.0, 1.0), p(2.0, 2.0), x, y), Some((0.0, 1.0)));
        assert_eq!(clip_segment(p(-5.0, -5.0), p(-1.0, 20.0), x, y), None);
        assert_eq!(clip_segment(p(11.0, 0.0), p(11.0, 10.0), x, y), None);
        assert_eq!(clip_segment(p(5.0, 5.0), p(f64::NAN, 5.0), x, y), None);
        let (t0, t1) = clip_segment(p(5.0, 5.0), p(1e12, -1e12), x, y).unwrap();
        assert_eq!(t0, 0.0);
        assert!(t1 > 0.0 && t1 < 1e-10, "{t1}");
    }
}
