//! Test scaffolding shared by the integration tests of the core: owned trajectories, a tiny
//! deterministic LCG, the Van der Pol system integrated by RK4.
#![allow(dead_code)]

use faer::{Mat, MatRef};
use koopfast::data::{Data, Trajectory};

/// An owned trajectory (row-major `x`: len x nx, `u`: len x nu).
#[derive(Clone, Debug)]
pub struct Traj {
    pub x: Vec<f64>,
    pub u: Vec<f64>,
    pub len: usize,
}

pub fn data_of(nx: usize, nu: usize, trajs: &[Traj]) -> Data<'_> {
    Data::new(
        nx,
        nu,
        trajs
            .iter()
            .map(|t| Trajectory {
                x: &t.x,
                u: &t.u,
                len: t.len,
            })
            .collect(),
    )
    .unwrap()
}

/// 64-bit LCG (Knuth's MMIX constants), top 53 bits as a uniform on [0, 1).
pub struct Lcg(pub u64);

impl Lcg {
    pub fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    pub fn range(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.next()
    }
    pub fn vec(&mut self, n: usize, a: f64, b: f64) -> Vec<f64> {
        (0..n).map(|_| self.range(a, b)).collect()
    }
    pub fn mat(&mut self, r: usize, c: usize, a: f64, b: f64) -> Mat<f64> {
        Mat::from_fn(r, c, |_, _| self.range(a, b))
    }
}

/// The paper's Van der Pol system.
pub fn vdp_rhs(x: [f64; 2], u: f64) -> [f64; 2] {
    [
        2.0 * x[1],
        -0.8 * x[0] + 2.0 * x[1] - 10.0 * x[0] * x[0] * x[1] + u,
    ]
}

/// Classical RK4 with the input held over the step.
pub fn rk4(x: [f64; 2], u: f64, h: f64) -> [f64; 2] {
    let add = |a: [f64; 2], b: [f64; 2], s: f64| [a[0] + s * b[0], a[1] + s * b[1]];
    let k1 = vdp_rhs(x, u);
    let k2 = vdp_rhs(add(x, k1, h / 2.0), u);
    let k3 = vdp_rhs(add(x, k2, h / 2.0), u);
    let k4 = vdp_rhs(add(x, k3, h), u);
    [
        x[0] + h / 6.0 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0]),
        x[1] + h / 6.0 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1]),
    ]
}

/// A Van der Pol trajectory of `len` snapshots with `u ~ U[-1, 1]`, Ts = 0.01 (nx = 2, nu = 1).
pub fn vdp_traj(len: usize, rng: &mut Lcg) -> Traj {
    let mut x = [rng.range(-1.0, 1.0), rng.range(-1.0, 1.0)];
    let mut xs = Vec::with_capacity(2 * len);
    let mut us = Vec::with_capacity(len);
    for _ in 0..len {
        let u = rng.range(-1.0, 1.0);
        xs.extend_from_slice(&x);
        us.push(u);
        x = rk4(x, u, 0.01);
    }
    Traj { x: xs, u: us, len }
}

/// Bitwise equality of two matrices.
pub fn same_bits(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> bool {
    a.nrows() == b.nrows()
        && a.ncols() == b.ncols()
        && (0..a.nrows())
            .all(|i| (0..a.ncols()).all(|j| a[(i, j)].to_bits() == b[(i, j)].to_bits()))
}
