//! Adam (eps 1e-5, as in CleanRL's PPO) with global gradient-norm clipping, written out
//! so that its moments can be checkpointed with the parameters (tch's optimiser keeps
//! its state out of reach).

use tch::{Kind, Tensor};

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
            if g.defined() {
                let _ = g.detach_().zero_();
            }
        }
    }

    /// Scales the gradients so that their global L2 norm is at most `max_norm`;
    /// returns the norm before clipping.
    pub fn clip_grad_norm(&mut self, max_norm: f64) -> f64 {
        let mut total = 0.0f64;
        for (_, p) in &self.params {
            let g = p.grad();
            if g.defined() {
                total += g.pow_tensor_scalar(2).sum(Kind::Double).double_value(&[]);
            }
        }
        let norm = total.sqrt();
        if norm > max_norm {
            let scale = max_norm / (norm + 1e-6);
            for (_, p) in &self.params {
                let mut g = p.grad();
                if g.defined() {
                    let _ = g.g_mul_scalar_(scale);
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
        tch::no_grad(|| {
            for (i, (_, p)) in self.params.iter_mut().enumerate() {
                let g = p.grad();
                if !g.defined() {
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

#[cfg(test)]
mod tests {
    use super::*;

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
