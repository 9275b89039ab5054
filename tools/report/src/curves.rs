//! A set of runs' per-epoch curves and what the report draws of them: mean and 95 % band per x.

use super::stats::{mean_ci95, mean_var};

/// A named set of per-epoch curves (one per run).
#[derive(Debug, Clone, PartialEq)]
pub struct Curves {
    pub label: String,
    pub runs: Vec<Vec<f32>>,
}

impl Curves {
    /// Per epoch: mean, band and n over the runs that reached it.
    pub(crate) fn per_epoch(&self) -> Vec<BandPoint> {
        let series: Vec<Vec<(f64, f64)>> =
            self.runs.iter().map(|r| r.iter().enumerate().map(|(e, x)| (e as f64, *x as f64)).collect()).collect();
        band(&series)
    }

    /// Per epoch: mean and standard deviation over the runs that reached it.
    pub(crate) fn mean_std(&self) -> Vec<(f64, f64)> {
        let epochs = self.runs.iter().map(Vec::len).max().unwrap_or(0);
        (0..epochs)
            .filter_map(|e| {
                let xs: Vec<f64> = self.runs.iter().filter_map(|r| r.get(e)).map(|x| *x as f64).collect();
                mean_var(&xs).map(|(m, v)| (m, v.sqrt()))
            })
            .collect()
    }

    pub(crate) fn finals(&self) -> Vec<f64> {
        self.runs.iter().filter_map(|r| r.last().map(|x| *x as f64)).collect()
    }
}

/// One x of a set of runs: their mean, the 95 % t-interval clipped to the values observed
/// there (it never reaches past the runs), and how many runs reach it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BandPoint {
    pub x: f64,
    pub mean: f64,
    pub low: f64,
    pub high: f64,
    pub n: usize,
}

/// Per x, a [`BandPoint`] over the series that reach it (`series[i][j]` is the j-th point of
/// series i; shorter series drop out where they end).
pub fn band(series: &[Vec<(f64, f64)>]) -> Vec<BandPoint> {
    let len = series.iter().map(Vec::len).max().unwrap_or(0);
    (0..len)
        .filter_map(|j| {
            let points: Vec<(f64, f64)> = series.iter().filter_map(|s| s.get(j).copied()).collect();
            let ys: Vec<f64> = points.iter().map(|p| p.1).filter(|y| y.is_finite()).collect();
            let x = points.iter().map(|p| p.0).sum::<f64>() / points.len() as f64;
            let (lo, hi) = ys.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), y| (l.min(*y), h.max(*y)));
            mean_ci95(&ys).map(|(mean, h)| BandPoint {
                x,
                mean,
                low: (mean - h).max(lo),
                high: (mean + h).min(hi),
                n: ys.len(),
            })
        })
        .collect()
}
