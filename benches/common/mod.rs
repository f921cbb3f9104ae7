//! Data shared by the criterion benches: the paper's forced Van der Pol oscillator (method.md,
//! "Van der Pol study"), RK4 at Ts = 0.01 s, inputs u ~ U[-1, 1] from a tiny LCG, states observed
//! with the paper's uniform noise U[0, c |x(0)|].
#![allow(dead_code)]

/// Tiny deterministic LCG (Knuth's MMIX constants); uniform on [0, 1) from the top 53 bits.
pub struct Lcg(pub u64);

impl Lcg {
    pub fn next_f64(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (self.0 >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next_f64()
    }
}

/// Van der Pol vector field `x1' = 2 x2`, `x2' = -0.8 x1 + 2 x2 - 10 x1^2 x2 + u`.
pub fn vdp(x: [f64; 2], u: f64) -> [f64; 2] {
    [
        2.0 * x[1],
        -0.8 * x[0] + 2.0 * x[1] - 10.0 * x[0] * x[0] * x[1] + u,
    ]
}

/// One RK4 step of length `h`, input held.
pub fn rk4(x: [f64; 2], u: f64, h: f64) -> [f64; 2] {
    let add = |a: [f64; 2], k: [f64; 2], s: f64| [a[0] + s * k[0], a[1] + s * k[1]];
    let k1 = vdp(x, u);
    let k2 = vdp(add(x, k1, 0.5 * h), u);
    let k3 = vdp(add(x, k2, 0.5 * h), u);
    let k4 = vdp(add(x, k3, h), u);
    [
        x[0] + h / 6.0 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0]),
        x[1] + h / 6.0 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1]),
    ]
}

/// One Van der Pol trajectory with `n_pairs` pairs: states (n_pairs + 1) x 2 with the paper's
/// noise U[0, c |x(0)|] added, inputs (n_pairs + 1) x 1 (the last one a filler), row-major.
pub fn vanderpol(n_pairs: usize, c: f64, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let mut rng = Lcg(seed);
    let mut x = [rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0)];
    let scale = [c * x[0].abs(), c * x[1].abs()];
    let n = n_pairs + 1;
    let mut xs = Vec::with_capacity(2 * n);
    let mut us = Vec::with_capacity(n);
    for _ in 0..n {
        let u = rng.uniform(-1.0, 1.0);
        xs.push(x[0] + scale[0] * rng.next_f64());
        xs.push(x[1] + scale[1] * rng.next_f64());
        us.push(u);
        x = rk4(x, u, 0.01);
    }
    (xs, us)
}

/// The data set of one trajectory (states with nx = 2, inputs with nu = 1, row-major).
pub fn one_trajectory<'a>(xs: &'a [f64], us: &'a [f64]) -> koopfast::data::Data<'a> {
    let len = us.len();
    koopfast::data::Data::new(2, 1, vec![koopfast::data::Trajectory { x: xs, u: us, len }]).unwrap()
}

/// The paper's noise model U[0, c |x(0)|] per state, with the `|x(0)|` of the LCG trajectory of
/// [`vanderpol`] with the same seed.
pub fn paper_noise(seed: u64, c: f64) -> koopfast::noise::NoiseModel {
    let mut rng = Lcg(seed);
    let x0 = [rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0)];
    koopfast::noise::NoiseModel::Uniform {
        low: vec![0.0; 2],
        high: vec![c * x0[0].abs(), c * x0[1].abs()],
    }
}

/// Trajectories as (states, inputs), each row-major.
pub type Walks = Vec<(Vec<f64>, Vec<f64>)>;

/// Large-dictionary data (issue 16): `n_traj` random walks of `len` pairs in nz = 5 (3 states,
/// 2 inputs, steps U[-0.05, 0.05] per coordinate), concatenated row-major per trajectory, and
/// `n_centers` Gaussian-RBF centres drawn from the snapshots (row-major, nz each).
pub fn random_walks(n_traj: usize, len: usize, n_centers: usize, seed: u64) -> (Walks, Vec<f64>) {
    let mut rng = Lcg(seed);
    let trajs: Walks = (0..n_traj)
        .map(|_| {
            let mut z = [0.0f64; 5];
            let (mut xs, mut us) = (Vec::new(), Vec::new());
            for _ in 0..=len {
                for v in z.iter_mut() {
                    *v += rng.uniform(-0.05, 0.05);
                }
                xs.extend_from_slice(&z[..3]);
                us.extend_from_slice(&z[3..]);
            }
            (xs, us)
        })
        .collect();
    let mut centers = Vec::with_capacity(5 * n_centers);
    for _ in 0..n_centers {
        let t = ((rng.next_f64() * n_traj as f64) as usize).min(n_traj - 1);
        let r = ((rng.next_f64() * (len + 1) as f64) as usize).min(len);
        centers.extend_from_slice(&trajs[t].0[3 * r..3 * r + 3]);
        centers.extend_from_slice(&trajs[t].1[2 * r..2 * r + 2]);
    }
    (trajs, centers)
}

/// The [`koopfast::data::Data`] over trajectories of 3 states and 2 inputs.
pub fn walks_data(trajs: &[(Vec<f64>, Vec<f64>)]) -> koopfast::data::Data<'_> {
    let ts = trajs
        .iter()
        .map(|(x, u)| koopfast::data::Trajectory {
            x,
            u,
            len: x.len() / 3,
        })
        .collect();
    koopfast::data::Data::new(3, 2, ts).unwrap()
}
