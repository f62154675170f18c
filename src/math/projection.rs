//! Fingerprint projections z = P f (the paper's random projection of features), derived only
//! from (kind, seed, dims) through the pinned [`Rng`], so the same codebook projects identically
//! forever (pinned by golden vectors).
//!
//! - `gaussian`: a stored d' x d f32 matrix, entries N(0, 1/d'); row i is drawn from
//!   `Rng::stream(seed, i)` so rows can be generated independently.
//! - `srht`: z = sqrt(1/d') S H D f, with D random ±1 signs (stream [`SIGN_STREAM`]), H the
//!   unnormalised ±1 Walsh–Hadamard transform over f zero-padded to m = next_power_of_two(d),
//!   S the first d' indices of a seeded Fisher–Yates shuffle of 0..m (stream [`SAMPLE_STREAM`]).
//!   Since |H x|^2 = m |x|^2 and each coordinate is kept with probability d'/m,
//!   E|z|^2 = |f|^2. Storage is O(m), time O(m log m).
//!
//! Any change to these definitions must bump [`PROJECTION_VERSION`].

use serde::{Deserialize, Serialize};

use super::rng::Rng;
use super::MathError;

/// Version of the projection definitions above; stored with each codebook.
pub const PROJECTION_VERSION: u32 = 1;

/// Rng stream of the SRHT signs (far from the small row numbers the Gaussian uses).
pub const SIGN_STREAM: u64 = 0x5352_4854_0000_0001;
/// Rng stream of the SRHT coordinate sample.
pub const SAMPLE_STREAM: u64 = 0x5352_4854_0000_0002;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ProjectionKind {
    Gaussian,
    Srht,
}

#[derive(Clone, Debug)]
enum Inner {
    Gaussian {
        /// Row-major d' x d.
        matrix: Vec<f32>,
    },
    Srht {
        /// true = flip the sign of feature j.
        flip: Vec<bool>,
        /// Hadamard coordinates kept, in output order.
        sample: Vec<u32>,
        padded_dim: usize,
    },
}

/// A ready-to-use projection.
#[derive(Clone, Debug)]
pub struct Projection {
    kind: ProjectionKind,
    feature_dim: usize,
    fingerprint_dim: usize,
    inner: Inner,
}

impl Projection {
    /// Heap bytes held: the gaussian matrix, or the srht's signs and sample.
    pub fn heap_bytes(&self) -> usize {
        match &self.inner {
            Inner::Gaussian { matrix } => 4 * matrix.capacity(),
            Inner::Srht { flip, sample, .. } => flip.capacity() + 4 * sample.capacity(),
        }
    }

    /// Builds the projection; a Gaussian matrix over `max_matrix_bytes` is refused.
    pub fn new(
        kind: ProjectionKind,
        seed: u64,
        feature_dim: usize,
        fingerprint_dim: usize,
        max_matrix_bytes: usize,
    ) -> Result<Projection, MathError> {
        if feature_dim == 0 || fingerprint_dim == 0 {
            return Err(MathError::InvalidParameter {
                name: "feature_dim / fingerprint_dim",
                value: format!("{feature_dim} / {fingerprint_dim}"),
                expected: "both dimensions must be >= 1",
            });
        }
        let inner = match kind {
            ProjectionKind::Gaussian => {
                let bytes = fingerprint_dim
                    .checked_mul(feature_dim)
                    .and_then(|x| x.checked_mul(4))
                    .unwrap_or(usize::MAX);
                if bytes > max_matrix_bytes {
                    return Err(MathError::MatrixTooLarge {
                        fingerprint_dim,
                        feature_dim,
                        bytes,
                        max_bytes: max_matrix_bytes,
                    });
                }
                let sd = 1.0 / (fingerprint_dim as f64).sqrt();
                let mut matrix = Vec::with_capacity(fingerprint_dim * feature_dim);
                for i in 0..fingerprint_dim {
                    let mut rng = Rng::stream(seed, i as u64);
                    matrix.extend((0..feature_dim).map(|_| (rng.normal() * sd) as f32));
                }
                Inner::Gaussian { matrix }
            }
            ProjectionKind::Srht => {
                let padded_dim =
                    feature_dim
                        .checked_next_power_of_two()
                        .ok_or(MathError::InvalidParameter {
                            name: "feature_dim",
                            value: feature_dim.to_string(),
                            expected: "feature_dim is too large to pad to a power of two",
                        })?;
                if fingerprint_dim > padded_dim || padded_dim > u32::MAX as usize {
                    return Err(MathError::InvalidParameter {
                        name: "fingerprint_dim",
                        value: fingerprint_dim.to_string(),
                        expected:
                            "srht needs fingerprint_dim <= feature_dim rounded up to a power \
                                   of two; use a smaller fingerprint_dim or gaussian",
                    });
                }
                let mut signs = Rng::stream(seed, SIGN_STREAM);
                let flip = (0..feature_dim)
                    .map(|_| signs.next_u64() >> 63 == 1)
                    .collect();
                let mut rng = Rng::stream(seed, SAMPLE_STREAM);
                let mut all: Vec<u32> = (0..padded_dim as u32).collect();
                for j in 0..fingerprint_dim {
                    let pick = j + rng.below((padded_dim - j) as u64) as usize;
                    all.swap(j, pick);
                }
                all.truncate(fingerprint_dim);
                Inner::Srht {
                    flip,
                    sample: all,
                    padded_dim,
                }
            }
        };
        Ok(Projection {
            kind,
            feature_dim,
            fingerprint_dim,
            inner,
        })
    }

    pub fn kind(&self) -> ProjectionKind {
        self.kind
    }
    pub fn feature_dim(&self) -> usize {
        self.feature_dim
    }
    pub fn fingerprint_dim(&self) -> usize {
        self.fingerprint_dim
    }

    /// Bytes held by the projection's tables (the matrix for gaussian).
    pub fn matrix_bytes(&self) -> usize {
        match &self.inner {
            Inner::Gaussian { matrix } => matrix.len() * 4,
            Inner::Srht { flip, sample, .. } => flip.len() + sample.len() * 4,
        }
    }

    /// z = P f, accumulated in f64 and returned as f32.
    pub fn project(&self, features: &[f32]) -> Result<Vec<f32>, MathError> {
        if features.len() != self.feature_dim {
            return Err(MathError::LengthMismatch {
                what: "features",
                expected: self.feature_dim,
                actual: features.len(),
            });
        }
        if let Some(index) = features.iter().position(|x| !x.is_finite()) {
            return Err(MathError::NonFinite {
                what: "features",
                index,
            });
        }
        match &self.inner {
            Inner::Gaussian { matrix } => Ok(matrix
                .chunks_exact(self.feature_dim)
                .map(|row| {
                    row.iter()
                        .zip(features)
                        .map(|(&p, &f)| p as f64 * f as f64)
                        .sum::<f64>() as f32
                })
                .collect()),
            Inner::Srht {
                flip,
                sample,
                padded_dim,
            } => {
                let mut x = vec![0.0f64; *padded_dim];
                for ((x, &f), &fl) in x.iter_mut().zip(features).zip(flip) {
                    *x = if fl { -(f as f64) } else { f as f64 };
                }
                fwht(&mut x);
                let scale = 1.0 / (self.fingerprint_dim as f64).sqrt();
                Ok(sample
                    .iter()
                    .map(|&j| (x[j as usize] * scale) as f32)
                    .collect())
            }
        }
    }
}

/// In-place unnormalised fast Walsh–Hadamard transform (Sylvester order); len a power of two.
fn fwht(x: &mut [f64]) {
    let n = x.len();
    let mut h = 1;
    while h < n {
        for block in x.chunks_exact_mut(2 * h) {
            let (a, b) = block.split_at_mut(h);
            for (u, v) in a.iter_mut().zip(b.iter_mut()) {
                let (p, q) = (*u, *v);
                *u = p + q;
                *v = p - q;
            }
        }
        h *= 2;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MB: usize = 1 << 20;

    fn features(d: usize, seed: u64) -> Vec<f32> {
        let mut r = Rng::new(seed);
        (0..d).map(|_| r.normal() as f32).collect()
    }

    #[test]
    fn fwht_matches_the_definition() {
        // H_ij = (-1)^popcount(i & j), applied naively.
        let x: Vec<f64> = (0..8).map(|i| (i * i) as f64 - 3.0).collect();
        let mut y = x.clone();
        fwht(&mut y);
        for (i, yi) in y.iter().enumerate() {
            let want: f64 = x
                .iter()
                .enumerate()
                .map(|(j, xj)| {
                    if (i & j).count_ones() % 2 == 0 {
                        *xj
                    } else {
                        -xj
                    }
                })
                .sum();
            assert_eq!(*yi, want);
        }
    }

    #[test]
    fn golden_vectors_pin_both_projections() {
        // GOLDEN VECTORS (computed once by this implementation, PROJECTION_VERSION 1): a change
        // here changes every codebook's fingerprints.
        let f: Vec<f32> = (0..10).map(|i| (i as f32 - 4.5) / 3.0).collect();
        let g = Projection::new(ProjectionKind::Gaussian, 1234, 10, 4, MB).unwrap();
        let s = Projection::new(ProjectionKind::Srht, 1234, 10, 4, MB).unwrap();
        let gz: Vec<u32> = g.project(&f).unwrap().iter().map(|x| x.to_bits()).collect();
        let sz: Vec<u32> = s.project(&f).unwrap().iter().map(|x| x.to_bits()).collect();
        assert_eq!(gz, GOLDEN_GAUSSIAN);
        assert_eq!(sz, GOLDEN_SRHT);
    }
    const GOLDEN_GAUSSIAN: [u32; 4] = [1068823654, 1041246100, 3191694815, 3219084514];
    const GOLDEN_SRHT: [u32; 4] = [3198855850, 3221225472, 1042983592, 3228215978];

    #[test]
    fn norm_is_preserved_in_expectation() {
        // Average |z|^2 / |f|^2 over seeds; each ratio has variance ~2/d', so 400 seeds give a
        // standard error of ~0.006 for d' = 128.
        let f = features(300, 8);
        let f2: f64 = f.iter().map(|&x| (x as f64).powi(2)).sum();
        for kind in [ProjectionKind::Gaussian, ProjectionKind::Srht] {
            let mut mean = 0.0;
            for seed in 0..400 {
                let p = Projection::new(kind, seed, 300, 128, MB).unwrap();
                let z = p.project(&f).unwrap();
                mean += z.iter().map(|&x| (x as f64).powi(2)).sum::<f64>() / f2 / 400.0;
            }
            assert!((mean - 1.0).abs() < 0.03, "{kind:?}: {mean}");
        }
    }

    #[test]
    fn srht_keeps_distinct_coordinates_and_is_linear() {
        let p = Projection::new(ProjectionKind::Srht, 5, 100, 128, MB).unwrap();
        // d' = m = 128 keeps every coordinate: then |z|^2 = m/d' |f|^2 = |f|^2 exactly.
        let f = features(100, 2);
        let z = p.project(&f).unwrap();
        let (nf, nz): (f64, f64) = (
            f.iter().map(|&x| (x as f64).powi(2)).sum(),
            z.iter().map(|&x| (x as f64).powi(2)).sum(),
        );
        assert!((nf - nz).abs() < 1e-5 * nf, "{nf} {nz}");
        assert!(Projection::new(ProjectionKind::Srht, 5, 100, 129, MB).is_err());
        assert_eq!(
            p.project(&f[..99]),
            Err(MathError::LengthMismatch {
                what: "features",
                expected: 100,
                actual: 99
            })
        );
    }

    #[test]
    fn gaussian_over_the_cap_names_the_cap_and_suggests_srht() {
        let err = Projection::new(ProjectionKind::Gaussian, 1, 230_400, 1024, 256 * MB)
            .unwrap_err()
            .to_string();
        assert!(err.contains("268435456") && err.contains("srht"), "{err}");
        let p = Projection::new(ProjectionKind::Gaussian, 1, 100, 16, MB).unwrap();
        assert_eq!(p.matrix_bytes(), 6400);
        // Entries have variance 1/d'.
        let Inner::Gaussian { matrix } = &p.inner else {
            unreachable!()
        };
        let var = matrix.iter().map(|&x| (x as f64).powi(2)).sum::<f64>() / matrix.len() as f64;
        assert!((var - 1.0 / 16.0).abs() < 0.005, "{var}");
    }

    #[test]
    fn srht_at_paper_scale_completes() {
        let t = std::time::Instant::now();
        let p = Projection::new(ProjectionKind::Srht, 3, 230_400, 1024, 0).unwrap();
        let f = features(230_400, 4);
        let z = p.project(&f).unwrap();
        println!("srht 230400 -> 1024: build+project {:?}", t.elapsed());
        assert_eq!(z.len(), 1024);
        assert!(p.matrix_bytes() < 2 * MB);
        let nf: f64 = f.iter().map(|&x| (x as f64).powi(2)).sum();
        let nz: f64 = z.iter().map(|&x| (x as f64).powi(2)).sum();
        // One draw: |z|^2/|f|^2 has sd ~ sqrt(2/1024) = 0.044.
        assert!((nz / nf - 1.0).abs() < 0.25, "{}", nz / nf);
    }
}
