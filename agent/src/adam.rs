//! Adam (eps 1e-5, as in CleanRL's PPO) with global gradient-norm clipping, written out
//! so that its moments can be checkpointed with the parameters (tch's optimiser keeps
//! its state out of reach).
//!
//! On the CPU the three passes (zeroing, clipping, the step) run over the tensors' own
//! memory in one loop per parameter instead of a dozen dispatched libtorch operations
//! per parameter: the network is small, and those operations' fixed cost was a sixth of
//! a PPO update. The host step does libtorch's float operations in libtorch's order, with
//! IEEE's square root, so it gives the same bits on every CPU and libtorch's values to the
//! last bit or two (a unit test compares them); on another device, or for a tensor that
//! is not contiguous `f32`, the libtorch operations run.

use tch::{Device, Kind, Tensor};

/// The elements of a contiguous `f32` CPU tensor, or `None` for any other tensor.
///
/// # Safety
/// No other reference to the tensor's elements may live while the slice does (the
/// caller passes distinct tensors, and nothing else reads them meanwhile).
// A `Tensor` is a handle to storage that any handle may write (a shallow clone's in-place
// operations change what every handle sees): the mutable slice from a shared handle is
// that, with the exclusivity the caller promises.
#[allow(clippy::mut_from_ref)]
pub(crate) unsafe fn host_f32(t: &Tensor) -> Option<&mut [f32]> {
    if !t.defined() || t.device() != Device::Cpu || t.kind() != Kind::Float || !t.is_contiguous() {
        return None;
    }
    let n = t.numel();
    if n == 0 {
        return Some(&mut []);
    }
    // SAFETY: a defined contiguous CPU tensor of `n` f32 elements starts at data_ptr;
    // exclusivity is the caller's promise.
    Some(unsafe { std::slice::from_raw_parts_mut(t.data_ptr() as *mut f32, n) })
}

/// Adam over a fixed list of parameters.
#[derive(Debug)]
pub struct Adam {
    params: Vec<(String, Tensor)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    /// Steps taken (bias correction).
    pub t: u64,
    /// β1.
    pub beta1: f64,
    /// β2.
    pub beta2: f64,
    /// ε.
    pub eps: f64,
}

impl Adam {
    /// Adam over `params` (named, sorted by name for stable checkpoints).
    pub fn new(mut params: Vec<(String, Tensor)>) -> Self {
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let m = params.iter().map(|(_, p)| p.zeros_like()).collect();
        let v = params.iter().map(|(_, p)| p.zeros_like()).collect();
        Self {
            params,
            m,
            v,
            t: 0,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-5,
        }
    }

    /// Zeroes every gradient.
    pub fn zero_grad(&mut self) {
        for (_, p) in &mut self.params {
            let mut g = p.grad();
            // SAFETY: the gradient alone is borrowed, for this statement.
            match unsafe { host_f32(&g) } {
                Some(s) => s.fill(0.0),
                None if g.defined() => {
                    let _ = g.detach_().zero_();
                }
                None => {}
            }
        }
    }

    /// Scales the gradients so that their global L2 norm is at most `max_norm`;
    /// returns the norm before clipping.
    pub fn clip_grad_norm(&mut self, max_norm: f64) -> f64 {
        let grads: Vec<Tensor> = self
            .params
            .iter()
            .map(|(_, p)| p.grad())
            .filter(Tensor::defined)
            .collect();
        let mut total = 0.0f64;
        for g in &grads {
            // SAFETY: one gradient at a time, read while nothing writes it.
            total += match unsafe { host_f32(g) } {
                // libtorch's: each square in f32, summed in f64.
                Some(s) => s.iter().map(|&x| (x * x) as f64).sum::<f64>(),
                None => g.pow_tensor_scalar(2).sum(Kind::Double).double_value(&[]),
            };
        }
        let norm = total.sqrt();
        if norm > max_norm {
            let scale = max_norm / (norm + 1e-6);
            for g in &grads {
                // SAFETY: as above.
                match unsafe { host_f32(g) } {
                    Some(s) => {
                        // libtorch multiplies a float tensor by the scalar cast to f32.
                        let k = scale as f32;
                        s.iter_mut().for_each(|x| *x *= k);
                    }
                    None => {
                        let _ = g.shallow_clone().g_mul_scalar_(scale);
                    }
                }
            }
        }
        norm
    }

    /// One Adam step with learning rate `lr`.
    pub fn step(&mut self, lr: f64) {
        self.t += 1;
        let bc1 = 1.0 - self.beta1.powi(self.t as i32);
        let bc2 = 1.0 - self.beta2.powi(self.t as i32);
        let host = HostStep {
            beta1: self.beta1 as f32,
            one_minus_beta1: (1.0 - self.beta1) as f32,
            beta2: self.beta2 as f32,
            one_minus_beta2: (1.0 - self.beta2) as f32,
            bc2: bc2 as f32,
            eps: self.eps as f32,
            step: (lr / bc1) as f32,
        };
        tch::no_grad(|| {
            for (i, (_, p)) in self.params.iter_mut().enumerate() {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                // SAFETY: parameter, gradient and moments are four distinct tensors, and
                // nothing else touches them during the step.
                let on_host = unsafe {
                    match (
                        host_f32(p),
                        host_f32(&g),
                        host_f32(&self.m[i]),
                        host_f32(&self.v[i]),
                    ) {
                        (Some(p), Some(g), Some(m), Some(v)) => {
                            host.step(p, g, m, v);
                            true
                        }
                        _ => false,
                    }
                };
                if on_host {
                    continue;
                }
                let _ = self.m[i].g_mul_scalar_(self.beta1);
                let _ = self.m[i].g_add_(&(&g * (1.0 - self.beta1)));
                let _ = self.v[i].g_mul_scalar_(self.beta2);
                let _ = self.v[i].g_add_(&(&g * &g * (1.0 - self.beta2)));
                let denom = (&self.v[i] / bc2).sqrt() + self.eps;
                let upd = &self.m[i] / &denom * (lr / bc1);
                let _ = p.g_sub_(&upd);
            }
        });
    }

    /// The moments as named tensors (`adam_m/<param>`, `adam_v/<param>`) for a checkpoint.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        for (i, (name, _)) in self.params.iter().enumerate() {
            out.push((format!("adam_m/{name}"), self.m[i].shallow_clone()));
            out.push((format!("adam_v/{name}"), self.v[i].shallow_clone()));
        }
        out
    }

    /// Restores the moments from named tensors; missing ones stay zero.
    pub fn load_state(&mut self, tensors: &[(String, Tensor)]) -> Result<(), String> {
        for (i, (name, p)) in self.params.iter().enumerate() {
            for (prefix, dst) in [("adam_m/", &mut self.m[i]), ("adam_v/", &mut self.v[i])] {
                let key = format!("{prefix}{name}");
                if let Some((_, t)) = tensors.iter().find(|(n, _)| *n == key) {
                    if t.size() != p.size() {
                        return Err(format!(
                            "{key}: shape {:?}, expected {:?}",
                            t.size(),
                            p.size()
                        ));
                    }
                    tch::no_grad(|| dst.copy_(t));
                }
            }
        }
        Ok(())
    }
}

/// One Adam step's constants as libtorch applies them to a float tensor (each scalar cast
/// to f32).
#[derive(Clone, Copy, Debug)]
struct HostStep {
    beta1: f32,
    one_minus_beta1: f32,
    beta2: f32,
    one_minus_beta2: f32,
    bc2: f32,
    eps: f32,
    /// lr / (1 − β1^t).
    step: f32,
}

impl HostStep {
    /// One parameter's step, element by element in the order of the libtorch operations
    /// (`m·β1 + g·(1−β1)`, `v·β2 + g·g·(1−β2)`, `p − m / (√(v / bc2) + ε) · step`; every
    /// operation rounded to f32, none fused). The square root is IEEE's correctly rounded
    /// one, the same on every CPU (libtorch's may be MKL's vector one, whose last bit
    /// follows the CPU's code path).
    fn step(&self, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
        for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m).zip(v) {
            let a = *m * self.beta1;
            let b = g * self.one_minus_beta1;
            *m = a + b;
            let a = *v * self.beta2;
            let b = g * g * self.one_minus_beta2;
            *v = a + b;
            let root = (*v / self.bc2).sqrt();
            *p -= *m / (root + self.eps) * self.step;
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A parameter of `n` values and a gradient for it, from a seed.
    pub(crate) fn param(n: usize, seed: u64, scale: f32) -> Vec<f32> {
        let mut x = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        (0..n)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                ((x >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * scale
            })
            .collect()
    }

    #[test]
    fn the_host_passes_give_libtorchs_values() {
        // The same parameters and gradients through the host passes and through libtorch's
        // operations (a strided view is not host-eligible: it takes the tensor route), for
        // several steps with clipping: the parameters and moments agree to the last bit or
        // two (the square roots may round differently).
        let shapes: [&[i64]; 3] = [&[32, 25], &[32], &[5, 64]];
        let make = |transposed: bool| -> (Vec<Tensor>, Adam) {
            let ps: Vec<Tensor> = shapes
                .iter()
                .enumerate()
                .map(|(i, s)| {
                    let n = s.iter().product::<i64>() as usize;
                    let t = Tensor::from_slice(&param(n, i as u64 + 1, 2.0)).view(*s);
                    let t = if transposed && s.len() == 2 {
                        // The same values, stored transposed: not contiguous.
                        t.tr().contiguous().tr()
                    } else {
                        t
                    };
                    t.set_requires_grad(true)
                })
                .collect();
            let named = ps
                .iter()
                .enumerate()
                .map(|(i, p)| (format!("p{i}"), p.shallow_clone()))
                .collect();
            (ps, Adam::new(named))
        };
        let (host_p, mut host) = make(false);
        let (torch_p, mut torch) = make(true);
        assert!(host_p[0].is_contiguous() && !torch_p[0].is_contiguous());
        for step in 0..5u64 {
            let mut norms = [0.0; 2];
            for (k, (ps, opt)) in [(&host_p, &mut host), (&torch_p, &mut torch)]
                .into_iter()
                .enumerate()
            {
                opt.zero_grad();
                let mut loss = Tensor::zeros([], (Kind::Float, Device::Cpu));
                for (i, p) in ps.iter().enumerate() {
                    let n = p.numel();
                    let w = Tensor::from_slice(&param(n, 100 * step + i as u64, 4.0))
                        .view(p.size().as_slice());
                    loss = loss + (p * &w).sum(Kind::Float) + (p * p).sum(Kind::Float) * 0.1;
                }
                loss.backward();
                norms[k] = opt.clip_grad_norm(0.5);
                opt.step(2.5e-3);
            }
            assert!(norms[0] > 0.5, "the test must clip: norm {}", norms[0]);
            assert!((norms[0] - norms[1]).abs() <= 1e-12 * norms[0], "{norms:?}");
            for (i, (a, b)) in host_p.iter().zip(&torch_p).enumerate() {
                let a = Vec::<f32>::try_from(a.detach().contiguous().flatten(0, -1)).unwrap();
                let b = Vec::<f32>::try_from(b.detach().contiguous().flatten(0, -1)).unwrap();
                for (x, y) in a.iter().zip(&b) {
                    assert!(
                        (x - y).abs() <= 4.0 * f32::EPSILON * y.abs().max(1e-3),
                        "parameter {i} after step {step}: {x} vs {y}"
                    );
                }
            }
        }
        for (a, b) in host.state().iter().zip(torch.state()) {
            assert_eq!(a.0, b.0);
            let close = a.1.allclose(&b.1.contiguous(), 1e-5, 1e-9, false);
            assert!(close, "{}", a.0);
        }
    }

    #[test]
    fn first_step_moves_by_lr_against_the_gradient_sign() {
        // With bias correction, Adam's first step is lr · g/|g| per coordinate.
        let p = Tensor::from_slice(&[1.0f32, -2.0]).set_requires_grad(true);
        let mut opt = Adam::new(vec![("p".into(), p.shallow_clone())]);
        let loss = (&p * Tensor::from_slice(&[3.0f32, -0.5])).sum(Kind::Float);
        opt.zero_grad();
        loss.backward();
        opt.step(0.1);
        let v: Vec<f32> = Vec::try_from(p.detach()).unwrap();
        assert!(
            (v[0] - 0.9).abs() < 1e-4 && (v[1] - -1.9).abs() < 1e-4,
            "{v:?}"
        );
    }

    #[test]
    fn clipping_scales_to_the_max_norm() {
        let p = Tensor::from_slice(&[0.0f32, 0.0]).set_requires_grad(true);
        let mut opt = Adam::new(vec![("p".into(), p.shallow_clone())]);
        let loss = (&p * Tensor::from_slice(&[3.0f32, 4.0])).sum(Kind::Float);
        opt.zero_grad();
        loss.backward();
        let n = opt.clip_grad_norm(1.0);
        assert!((n - 5.0).abs() < 1e-6);
        let g: Vec<f32> = Vec::try_from(p.grad()).unwrap();
        assert!(
            (g[0] - 0.6).abs() < 1e-5 && (g[1] - 0.8).abs() < 1e-5,
            "{g:?}"
        );
    }
}
