//! What several benches share.

use std::time::Instant;

/// The median of 5 timed runs of `f`, in seconds.
pub fn median_of_5(f: &dyn Fn() -> usize) -> f64 {
    let mut t: Vec<f64> = (0..5)
        .map(|_| {
            let s = Instant::now();
            std::hint::black_box(f());
            s.elapsed().as_secs_f64()
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[2]
}
