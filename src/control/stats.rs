//! Timing statistics as fixed histograms (0.1 µs bins below 100 µs, 1 µs bins up to 20 ms):
//! recording is a counter increment, percentiles are read off the cumulative counts.

/// Fine bins: 0.1 µs wide, up to `FINE_LIMIT_NS`.
const FINE_BIN_NS: u64 = 100;
const FINE_LIMIT_NS: u64 = 100_000;
const FINE_BINS: usize = (FINE_LIMIT_NS / FINE_BIN_NS) as usize;
/// Coarse bins: 1 µs wide, from `FINE_LIMIT_NS` to `LIMIT_NS`.
const COARSE_BIN_NS: u64 = 1000;
const LIMIT_NS: u64 = 20_000_000;
const BINS: usize = FINE_BINS + ((LIMIT_NS - FINE_LIMIT_NS) / COARSE_BIN_NS) as usize;

/// Below this many samples a p99.9 is the largest few samples, not a percentile: it is not
/// reported (the maximum is).
pub const MIN_COUNT_FOR_P999: u64 = 10_000;

/// A histogram of durations.
#[derive(Clone)]
pub struct Histogram {
    counts: Box<[u64; BINS]>,
    overflow: u64,
    total: u64,
    sum_ns: u64,
    max_ns: u64,
}

impl Default for Histogram {
    fn default() -> Self {
        Histogram {
            counts: Box::new([0; BINS]),
            overflow: 0,
            total: 0,
            sum_ns: 0,
            max_ns: 0,
        }
    }
}

/// Percentiles of a histogram, µs. `p999_us` is `None` below [`MIN_COUNT_FOR_P999`] samples.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct Percentiles {
    pub count: u64,
    pub mean_us: f64,
    pub p50_us: f64,
    pub p99_us: f64,
    pub p999_us: Option<f64>,
    pub max_us: f64,
}

impl std::fmt::Display for Percentiles {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "p50 {:>7.1} us  p99 {:>7.1} us  ",
            self.p50_us, self.p99_us
        )?;
        match self.p999_us {
            Some(p) => write!(f, "p99.9 {p:>7.1} us  ")?,
            None => write!(f, "p99.9       -     ")?,
        }
        write!(
            f,
            "max {:>8.1} us  mean {:>7.1} us  (n = {})",
            self.max_us, self.mean_us, self.count
        )
    }
}

/// The bin a duration falls in (`BINS` = overflow).
fn bin_of(ns: u64) -> usize {
    if ns < FINE_LIMIT_NS {
        (ns / FINE_BIN_NS) as usize
    } else if ns < LIMIT_NS {
        FINE_BINS + ((ns - FINE_LIMIT_NS) / COARSE_BIN_NS) as usize
    } else {
        BINS
    }
}

/// The upper edge of bin `i`, µs.
fn upper_edge_us(i: usize) -> f64 {
    if i < FINE_BINS {
        ((i as u64 + 1) * FINE_BIN_NS) as f64 / 1000.0
    } else {
        (FINE_LIMIT_NS + (i - FINE_BINS + 1) as u64 * COARSE_BIN_NS) as f64 / 1000.0
    }
}

impl std::fmt::Debug for Histogram {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Histogram({})", self.percentiles())
    }
}

impl Histogram {
    /// Adds another histogram's samples (several runs pooled).
    pub fn merge(&mut self, other: &Histogram) {
        for (a, b) in self.counts.iter_mut().zip(other.counts.iter()) {
            *a += b;
        }
        self.overflow += other.overflow;
        self.total += other.total;
        self.sum_ns = self.sum_ns.saturating_add(other.sum_ns);
        self.max_ns = self.max_ns.max(other.max_ns);
    }

    pub fn record_ns(&mut self, ns: u64) {
        match self.counts.get_mut(bin_of(ns)) {
            Some(c) => *c += 1,
            None => self.overflow += 1,
        }
        self.total += 1;
        self.sum_ns = self.sum_ns.saturating_add(ns);
        self.max_ns = self.max_ns.max(ns);
    }

    pub fn count(&self) -> u64 {
        self.total
    }

    /// Samples above `ns` (to the bin: a threshold on a bin edge is exact).
    pub fn count_above_ns(&self, ns: u64) -> u64 {
        let from = bin_of(ns);
        self.overflow + self.counts.get(from..).map_or(0, |c| c.iter().sum::<u64>())
    }

    /// The smallest bin's upper edge below which a fraction `q` of samples lie, µs.
    pub fn quantile_us(&self, q: f64) -> f64 {
        self.quantiles_us([q])[0]
    }

    /// Several quantiles (ascending) in one pass over the bins.
    fn quantiles_us<const N: usize>(&self, qs: [f64; N]) -> [f64; N] {
        let max_us = self.max_ns as f64 / 1000.0;
        let mut out = [max_us; N];
        if self.total == 0 {
            return [0.0; N];
        }
        let targets = qs.map(|q| ((self.total as f64) * q).ceil().max(1.0) as u64);
        let mut k = 0;
        let mut seen = 0;
        for (i, c) in self.counts.iter().enumerate() {
            seen += c;
            while k < N && seen >= targets[k] {
                // A bin's edge can lie above the largest sample in it.
                out[k] = upper_edge_us(i).min(max_us);
                k += 1;
            }
            if k == N {
                break;
            }
        }
        out
    }

    pub fn percentiles(&self) -> Percentiles {
        let [p50_us, p99_us, p999_us] = self.quantiles_us([0.5, 0.99, 0.999]);
        Percentiles {
            count: self.total,
            mean_us: if self.total > 0 {
                self.sum_ns as f64 / self.total as f64 / 1000.0
            } else {
                0.0
            },
            p50_us,
            p99_us,
            p999_us: (self.total >= MIN_COUNT_FOR_P999).then_some(p999_us),
            max_us: self.max_ns as f64 / 1000.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_of_a_known_spread() {
        let mut h = Histogram::default();
        for us in 1..=1000u64 {
            h.record_ns(us * 1000 - 500);
        }
        let p = h.percentiles();
        assert_eq!(p.count, 1000);
        assert_eq!(p.p50_us, 500.0);
        assert_eq!(p.p99_us, 990.0);
        assert_eq!(p.p999_us, None, "1000 samples have no p99.9");
        assert!((p.max_us - 999.5).abs() < 1e-9);
        assert!((p.mean_us - 500.0).abs() < 1e-9);
        assert_eq!(h.count_above_ns(900_000), 100);
    }

    #[test]
    fn sub_microsecond_durations_keep_their_resolution() {
        let mut h = Histogram::default();
        for k in 0..20_000u64 {
            // 0.25 µs most of the time, 3.05 µs one time in a hundred.
            h.record_ns(if k % 100 == 0 { 3050 } else { 250 });
        }
        let p = h.percentiles();
        assert!((p.p50_us - 0.3).abs() < 1e-9, "{p:?}");
        assert!((p.p99_us - 0.3).abs() < 1e-9, "{p:?}");
        assert_eq!(p.p999_us, Some(3.05));
        assert_eq!(p.max_us, 3.05);
    }
}
