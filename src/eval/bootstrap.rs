//! Resampling statistics: percentiles, and the paired bootstrap that tells a real difference
//! between two modes from the noise of a small set of frames.
//!
//! **Paired bootstrap.** Each series holds, per frame, a difference between two modes on that
//! frame (say true detections of `adaptive` minus those of `sahi`). A resample draws as many frames
//! as there are, with replacement, and sums the chosen frames' differences; every series of one
//! call uses the same draws, so both modes always see the same frames (paired). The 95 % interval
//! is the 2.5th to 97.5th percentile of the resampled sums. Draws come from ChaCha8 seeded with
//! a fixed seed, so a report is reproducible bit for bit.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// Resamples per comparison (the issue asks for at least 2000; 10 000 keeps the interval ends
/// stable to the unit on count data and costs milliseconds).
pub const RESAMPLES: usize = 10_000;

/// The fixed seed of every report's bootstrap.
pub const SEED: u64 = 0x5eed_0013;

/// Linear-interpolated percentile (`q` in 0..=1) of unsorted values; NaN when empty.
pub fn percentile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    sorted_percentile(&v, q)
}

fn sorted_percentile(v: &[f64], q: f64) -> f64 {
    let pos = q.clamp(0.0, 1.0) * (v.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    v[lo] + (v[hi] - v[lo]) * (pos - lo as f64)
}

/// A summed difference and its 95 % bootstrap interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Interval {
    /// The sum over the frames actually run.
    pub diff: f64,
    /// 2.5th and 97.5th percentiles of the resampled sums.
    pub ci95: [f64; 2],
}

impl Interval {
    /// The interval holds 0: the difference may be noise.
    pub fn within_noise(&self) -> bool {
        self.ci95[0] <= 0.0 && self.ci95[1] >= 0.0
    }
}

/// Paired bootstrap of sums: `series[k][i]` is series `k`'s value on frame `i` (all series as long
/// as each other). Every resample draws one set of frame indices and sums every series over it.
/// No frames: every interval is `[0, 0]`.
pub fn paired_sums(series: &[Vec<f64>], resamples: usize, seed: u64) -> Vec<Interval> {
    let n = series.first().map_or(0, Vec::len);
    if n == 0 || series.iter().any(|s| s.len() != n) || resamples == 0 {
        return series
            .iter()
            .map(|s| Interval {
                diff: s.iter().sum(),
                ci95: [0.0; 2],
            })
            .collect();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut sums = vec![Vec::with_capacity(resamples); series.len()];
    let mut draw = vec![0usize; n];
    for _ in 0..resamples {
        for d in &mut draw {
            *d = rng.random_range(0..n);
        }
        for (s, out) in series.iter().zip(&mut sums) {
            out.push(draw.iter().map(|&i| s[i]).sum::<f64>());
        }
    }
    series
        .iter()
        .zip(sums)
        .map(|(s, mut r)| {
            r.sort_by(f64::total_cmp);
            Interval {
                diff: s.iter().sum(),
                ci95: [sorted_percentile(&r, 0.025), sorted_percentile(&r, 0.975)],
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_interpolate() {
        let v = [4.0, 1.0, 3.0, 2.0];
        assert_eq!(percentile(&v, 0.5), 2.5);
        assert_eq!(percentile(&v, 0.0), 1.0);
        assert_eq!(percentile(&v, 1.0), 4.0);
        assert!((percentile(&v, 0.95) - 3.85).abs() < 1e-12);
        assert!(percentile(&[], 0.5).is_nan());
    }

    #[test]
    fn the_same_seed_gives_the_same_interval() {
        let s = vec![vec![1.0, -2.0, 0.0, 3.0, 0.0, 1.0, -1.0, 2.0]];
        let a = paired_sums(&s, 2000, 7);
        assert_eq!(a, paired_sums(&s, 2000, 7));
        assert_eq!(a[0].diff, 4.0);
        assert!(a[0].ci95[0] < 4.0 && a[0].ci95[1] > 4.0, "{a:?}");
    }

    #[test]
    fn pairing_keeps_a_steady_gain_out_of_noise() {
        // Frames differ wildly (0 to 30 detections), but the mode finds exactly one more on every
        // frame. Paired, the difference is +17 on every resample; the unpaired difference of the
        // two totals would spread over tens.
        let reference: Vec<f64> = (0..17).map(|i| f64::from((i * 7) % 31)).collect();
        let mode: Vec<f64> = reference.iter().map(|r| r + 1.0).collect();
        let diff: Vec<f64> = mode.iter().zip(&reference).map(|(m, r)| m - r).collect();
        let i = paired_sums(&[diff], RESAMPLES, SEED)[0];
        assert_eq!((i.diff, i.ci95), (17.0, [17.0, 17.0]));
        assert!(!i.within_noise());
        // One frame with +1 and the rest 0: the frame is left out of about (16/17)^17 = 36 % of
        // the resamples, so the interval reaches 0: noise.
        let mut one = vec![0.0; 17];
        one[3] = 1.0;
        let i = paired_sums(&[one], RESAMPLES, SEED)[0];
        assert_eq!(i.diff, 1.0);
        assert_eq!(i.ci95[0], 0.0);
        assert!(i.within_noise() && i.ci95[1] >= 2.0, "{i:?}");
        // Several series share the draws: a series and its negation give mirrored intervals.
        let s = vec![vec![2.0, -1.0, 0.0, 4.0, 1.0], vec![-2.0, 1.0, 0.0, -4.0, -1.0]];
        let r = paired_sums(&s, 4000, SEED);
        assert!(
            (r[0].ci95[0] + r[1].ci95[1]).abs() < 1e-9 && (r[0].ci95[1] + r[1].ci95[0]).abs() < 1e-9,
            "{r:?}"
        );
    }

    #[test]
    fn no_frames_no_interval() {
        assert_eq!(paired_sums(&[vec![]], 100, 1)[0].ci95, [0.0, 0.0]);
        assert!(paired_sums(&[], 100, 1).is_empty());
    }
}
