//! How far a sample lies from the data a reused model learned first (model reuse): its
//! nearest-neighbour distance among the earlier run's inputs, in units of their spread,
//! against the distances those inputs have among themselves. A sample far outside is
//! one the reused model was asked to predict by extrapolation.

/// The inputs (`[x_n; a_n]`) of an earlier run's samples of one stage.
#[derive(Debug, Clone)]
pub struct Coverage {
    mean: Vec<f64>,
    scale: Vec<f64>,
    points: Vec<Vec<f64>>,
    far: f64,
}

/// Samples farther than this many times the 95th percentile of the data's own
/// nearest-neighbour distances count as far outside it.
const FAR_FACTOR: f64 = 2.0;

impl Coverage {
    /// The coverage of `inputs` (rows of equal length); `None` with fewer than 2.
    pub fn of(inputs: &[Vec<f64>]) -> Option<Self> {
        let n = inputs.len();
        let dim = inputs.first()?.len();
        if n < 2 || inputs.iter().any(|x| x.len() != dim) {
            return None;
        }
        let mean: Vec<f64> = (0..dim)
            .map(|j| inputs.iter().map(|x| x[j]).sum::<f64>() / n as f64)
            .collect();
        let scale: Vec<f64> = (0..dim)
            .map(|j| {
                let var = inputs.iter().map(|x| (x[j] - mean[j]).powi(2)).sum::<f64>() / n as f64;
                // A component the data never varied: any change of it is far.
                var.sqrt().max(1e-6 * (1.0 + mean[j].abs()))
            })
            .collect();
        let mut c = Self {
            points: Vec::new(),
            far: f64::INFINITY,
            mean,
            scale,
        };
        c.points = inputs.iter().map(|x| c.standardised(x)).collect();
        let mut own: Vec<f64> = (0..n)
            .map(|i| nearest(&c.points, &c.points[i], Some(i)))
            .collect();
        own.sort_by(f64::total_cmp);
        let p95 = own[((0.95 * (n - 1) as f64).round() as usize).min(n - 1)];
        c.far = FAR_FACTOR * p95;
        Some(c)
    }

    fn standardised(&self, x: &[f64]) -> Vec<f64> {
        x.iter()
            .zip(self.mean.iter().zip(&self.scale))
            .map(|(v, (m, s))| (v - m) / s)
            .collect()
    }

    /// Distance of `x` to the nearest of the data's inputs, in units of their spread.
    pub fn distance(&self, x: &[f64]) -> f64 {
        nearest(&self.points, &self.standardised(x), None)
    }

    /// The distance beyond which a sample is far outside the data.
    pub fn far(&self) -> f64 {
        self.far
    }
}

/// Euclidean distance from `x` to the nearest of `points`, skipping index `skip`.
fn nearest(points: &[Vec<f64>], x: &[f64], skip: Option<usize>) -> f64 {
    points
        .iter()
        .enumerate()
        .filter(|&(i, _)| Some(i) != skip)
        .map(|(_, p)| p.iter().zip(x).map(|(a, b)| (a - b).powi(2)).sum::<f64>())
        .fold(f64::INFINITY, f64::min)
        .sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Point `i` of a low-discrepancy sequence in the unit square.
    fn spread(i: usize) -> (f64, f64) {
        let f = |a: f64| (i as f64 * a).fract();
        (f(0.754_877_666), f(0.569_840_291))
    }

    #[test]
    fn samples_inside_the_data_are_near_and_beyond_it_far() {
        // A cloud: x in [0, 1], y in [0, 100] (other units), z never varied.
        let data: Vec<Vec<f64>> = (0..200)
            .map(|i| {
                let (x, y) = spread(i);
                vec![x, 100.0 * y, 0.5]
            })
            .collect();
        let c = Coverage::of(&data).expect("coverage");
        assert!(c.far().is_finite() && c.far() > 0.0);
        // Inside: the data's own points and new ones from the same cloud.
        assert_eq!(c.distance(&data[7]), 0.0);
        let inside = (1000..1100)
            .filter(|&i| {
                let (x, y) = spread(i);
                c.distance(&[x, 100.0 * y, 0.5]) > c.far()
            })
            .count();
        assert!(
            inside <= 2,
            "{inside} of 100 points of the cloud called far"
        );
        // Beyond the cloud along x (scale-free: 0.5 beyond is 1.7 sd), and off the
        // component the data never varied.
        assert!(c.distance(&[2.0, 50.0, 0.5]) > c.far());
        assert!(c.distance(&[0.5, 50.0, 0.51]) > c.far());
        assert!(c.distance(&[0.5, 50.0, 0.5]) < c.far());
        assert!(Coverage::of(&data[..1]).is_none());
        assert!(Coverage::of(&[vec![0.0, 1.0], vec![0.0]]).is_none());
    }
}
