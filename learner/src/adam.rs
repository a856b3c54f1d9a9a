//! Adam (Kingma & Ba 2015) with PyTorch's update rule, written out so that its moments
//! are plain tensors a checkpoint can save and restore exactly.
//!
//! `m = b1 m + (1-b1) g; v = b2 v + (1-b2) g^2;
//!  p -= lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)`.
//!
//! On the CPU one step is a single fused pass per parameter ([`fused`]): it reads the
//! weight, its gradient (f32, or bf16 from a mixed-precision working copy) and both
//! moments, writes the weight and moments back and, in mixed precision, the new weight's
//! bf16 copy. Gradients come from `Tensor::run_backward`, or from the host update
//! ([`crate::hostmlp`], as tensors viewing its buffers), and are handed to
//! [`Adam::step_grads`], so none is accumulated into a parameter's `.grad` and none needs
//! clearing. The tensor-op form (about twenty passes
//! over memory a parameter) remains for other devices.

use crate::simd::{self, Simd};
use tch::{Device, Kind, Tensor};

/// Adam's state for a fixed, ordered list of parameters.
#[derive(Debug)]
pub struct Adam {
    /// Learning rate.
    pub lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    /// Steps taken.
    pub t: u64,
    /// First moments, one per parameter.
    pub m: Vec<Tensor>,
    /// Second moments, one per parameter.
    pub v: Vec<Tensor>,
}

/// One step's constants.
#[derive(Debug, Clone, Copy)]
struct Coef {
    beta1: f32,
    beta2: f32,
    /// `1 - b1` and `1 - b2`, taken in f64 (`1 - 0.999` in f32 is off by 5e-5).
    one_m_b1: f32,
    one_m_b2: f32,
    /// `sqrt(1 - b2^t)`.
    bc2: f32,
    eps: f32,
    /// `lr / (1 - b1^t)`.
    step: f32,
}

impl Adam {
    /// Zero moments for `params`.
    pub fn new(params: &[Tensor], lr: f64) -> Self {
        let zeros = |p: &Tensor| p.zeros_like();
        Adam {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            t: 0,
            m: params.iter().map(zeros).collect(),
            v: params.iter().map(zeros).collect(),
        }
    }

    /// Zero moments and no steps taken, as [`Adam::new`] leaves them.
    pub fn reset(&mut self) {
        self.t = 0;
        tch::no_grad(|| {
            for x in self.m.iter_mut().chain(self.v.iter_mut()) {
                let _ = x.zero_();
            }
        });
    }

    fn coef(&mut self) -> Coef {
        self.t += 1;
        let bc1 = 1.0 - self.beta1.powi(self.t as i32);
        let bc2 = (1.0 - self.beta2.powi(self.t as i32)).sqrt();
        Coef {
            beta1: self.beta1 as f32,
            beta2: self.beta2 as f32,
            one_m_b1: (1.0 - self.beta1) as f32,
            one_m_b2: (1.0 - self.beta2) as f32,
            bc2: bc2 as f32,
            eps: self.eps as f32,
            step: (self.lr / bc1) as f32,
        }
    }

    /// One update from the gradients held by `params`; clears them afterwards.
    pub fn step(&mut self, params: &mut [Tensor]) {
        let grads: Vec<Tensor> = params.iter().map(|p| p.grad()).collect();
        self.step_grads(params, &grads, None);
        for p in params.iter_mut() {
            p.zero_grad();
        }
    }

    /// One update of `params` from `grads` (one per parameter, in its order, f32 or bf16;
    /// an undefined one skips its parameter), as `Tensor::run_backward` returns them: no
    /// gradient is accumulated into or cleared from a parameter. With `work`, the new
    /// weights are also written into those working copies (another precision).
    pub fn step_grads(
        &mut self,
        params: &mut [Tensor],
        grads: &[Tensor],
        mut work: Option<&mut [Tensor]>,
    ) {
        let c = self.coef();
        tch::no_grad(|| {
            for (i, ((p, m), v)) in params
                .iter_mut()
                .zip(self.m.iter_mut())
                .zip(self.v.iter_mut())
                .enumerate()
            {
                let g = &grads[i];
                if g.defined() {
                    apply(c, p, m, v, g, work.as_deref_mut().map(|w| &mut w[i]));
                }
            }
        });
    }
}

/// Whether `t` is a contiguous CPU tensor of `kind` with `n` elements (a flat slice).
fn flat(t: &Tensor, kind: Kind, n: usize) -> bool {
    t.device() == Device::Cpu && t.kind() == kind && t.is_contiguous() && t.numel() == n
}

/// One Adam step of `p` from `g`, on the CPU as one fused pass where every tensor is a
/// flat slice, else in tensor ops. `out`, if given, receives the new weights.
fn apply(
    c: Coef,
    p: &mut Tensor,
    m: &mut Tensor,
    v: &mut Tensor,
    g: &Tensor,
    out: Option<&mut Tensor>,
) {
    let n = p.numel();
    if n == 0 {
        return;
    }
    // A convolution's weight gradient comes back channels-last from channels-last inputs:
    // one copy into the plain layout keeps it on the fused pass.
    let g = if g.device() == Device::Cpu && !g.is_contiguous() { g.contiguous() } else { g.shallow_clone() };
    let g = &g;
    let plain = [&*p, &*m, &*v].iter().all(|t| flat(t, Kind::Float, n));
    let g_kind = [Kind::Float, Kind::BFloat16]
        .into_iter()
        .find(|&k| flat(g, k, n));
    let out_ok = out
        .as_ref()
        .is_none_or(|o| flat(o, Kind::BFloat16, n) || flat(o, Kind::Float, n));
    // The fused pass writes through raw slices: it needs the five memory ranges apart.
    let mut ranges: Vec<(usize, usize)> = [Some(&*p), Some(&*m), Some(&*v), Some(g), out.as_deref()]
        .into_iter()
        .flatten()
        .map(|t| (t.data_ptr() as usize, t.data_ptr() as usize + n * t.kind().elt_size_in_bytes()))
        .collect();
    ranges.sort_unstable();
    let apart = ranges.windows(2).all(|w| w[0].1 <= w[1].0);
    if plain && out_ok && apart {
        if let Some(gk) = g_kind {
            // SAFETY: every pointer below is a contiguous CPU tensor of `n > 0` elements of
            // the kind it is read as (checked by `flat`), and their memory ranges do not
            // overlap (checked above), so the slices alias nothing; no other code touches
            // them during the step.
            unsafe {
                let sl = |t: &Tensor| std::slice::from_raw_parts_mut(t.data_ptr() as *mut f32, n);
                let (ps, ms, vs) = (sl(p), sl(m), sl(v));
                let grad = match gk {
                    Kind::Float => {
                        Grad::F32(std::slice::from_raw_parts(g.data_ptr() as *const f32, n))
                    }
                    _ => Grad::Bf16(std::slice::from_raw_parts(g.data_ptr() as *const u16, n)),
                };
                let dst = match &out {
                    Some(o) if o.kind() == Kind::BFloat16 => {
                        Out::Bf16(std::slice::from_raw_parts_mut(o.data_ptr() as *mut u16, n))
                    }
                    Some(o) => {
                        Out::F32(std::slice::from_raw_parts_mut(o.data_ptr() as *mut f32, n))
                    }
                    None => Out::None,
                };
                fused(c, ps, ms, vs, grad, dst);
            }
            return;
        }
    }
    let g = g.to_kind(Kind::Float);
    // In place, few passes: m <- lerp(m, g, 1-b1); v <- lerp(v, g^2, 1-b2); the step size
    // is folded into the denominator so one addcdiv applies it.
    let _ = m.lerp_(&g, c.one_m_b1 as f64);
    let _ = v.lerp_(&g.square(), c.one_m_b2 as f64);
    let mut denom = v.sqrt();
    let _ = denom
        .g_div_scalar_(c.bc2 as f64)
        .g_add_scalar_(c.eps as f64)
        .g_mul_scalar_(-1.0 / c.step as f64);
    let _ = p.addcdiv_(m, &denom);
    if let Some(o) = out {
        o.copy_(p);
    }
}

/// A gradient as the fused pass reads it.
enum Grad<'a> {
    F32(&'a [f32]),
    Bf16(&'a [u16]),
}

/// Where the fused pass writes the new weights' working copy.
enum Out<'a> {
    None,
    F32(&'a mut [f32]),
    Bf16(&'a mut [u16]),
}

/// f32 from bf16 bits.
#[inline]
fn bf16_to_f32(b: u16) -> f32 {
    f32::from_bits((b as u32) << 16)
}

/// bf16 bits of `x`, rounded to nearest even (as libtorch converts); NaN stays NaN.
#[inline]
pub fn f32_to_bf16(x: f32) -> u16 {
    let bits = x.to_bits();
    if x.is_nan() {
        return ((bits >> 16) | 0x40) as u16;
    }
    let round = 0x7FFF + ((bits >> 16) & 1);
    (bits.wrapping_add(round) >> 16) as u16
}

/// The fused Adam pass over one parameter, on one thread: splitting it over this machine's
/// two cores measured slower. It runs as wide as the CPU's vector units allow
/// ([`crate::simd`]): for the Nature CNN's 3.3M weights (92 MB read and written in mixed
/// precision) 2.7-3.3 ms at AVX-512's sixteen lanes against 6.1-6.8 ms at the baseline's
/// four, near that machine's copy bandwidth (27 GB/s).
fn fused(c: Coef, p: &mut [f32], m: &mut [f32], v: &mut [f32], g: Grad, out: Out) {
    fused_at(simd::level(), c, p, m, v, g, out)
}

/// [`fused`] at level `level`, or at the widest the CPU has if that is narrower.
fn fused_at(level: Simd, c: Coef, p: &mut [f32], m: &mut [f32], v: &mut [f32], g: Grad, out: Out) {
    #[cfg(target_arch = "x86_64")]
    match simd::clamp(level) {
        // SAFETY: `clamp` keeps the level to what the CPU has, and each function is
        // compiled for exactly its level's features.
        Simd::Avx512 => return unsafe { fused_avx512(c, p, m, v, g, out) },
        // SAFETY: as above.
        Simd::Avx2 => return unsafe { fused_avx2(c, p, m, v, g, out) },
        Simd::Baseline => {}
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = level;
    fused_body(c, p, m, v, g, out)
}

/// [`fused_body`] compiled for AVX-512: the same operations in the same order (IEEE
/// square root and division round exactly, and nothing is fused into an FMA), so the same
/// bits, sixteen lanes at a time. The pass is bound by its square roots and divisions at
/// the four lanes of the baseline x86-64 target.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
unsafe fn fused_avx512(c: Coef, p: &mut [f32], m: &mut [f32], v: &mut [f32], g: Grad, out: Out) {
    fused_body(c, p, m, v, g, out)
}

/// [`fused_body`] compiled for AVX2, as [`fused_avx512`]: eight lanes at a time.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn fused_avx2(c: Coef, p: &mut [f32], m: &mut [f32], v: &mut [f32], g: Grad, out: Out) {
    fused_body(c, p, m, v, g, out)
}

#[inline(always)]
fn fused_body(c: Coef, p: &mut [f32], m: &mut [f32], v: &mut [f32], g: Grad, out: Out) {
    // One loop per (gradient, output) kind, so each is a straight loop the compiler
    // vectorises.
    #[inline(always)]
    fn one(c: Coef, p: &mut f32, m: &mut f32, v: &mut f32, g: f32) -> f32 {
        *m = c.beta1 * *m + c.one_m_b1 * g;
        *v = c.beta2 * *v + c.one_m_b2 * g * g;
        let denom = v.sqrt() / c.bc2 + c.eps;
        *p -= c.step * (*m / denom);
        *p
    }
    let pmv = p.iter_mut().zip(m.iter_mut()).zip(v.iter_mut());
    match (g, out) {
        (Grad::F32(g), Out::None) => {
            for (((p, m), v), g) in pmv.zip(g.iter()) {
                one(c, p, m, v, *g);
            }
        }
        (Grad::F32(g), Out::F32(o)) => {
            for ((((p, m), v), g), o) in pmv.zip(g.iter()).zip(o.iter_mut()) {
                *o = one(c, p, m, v, *g);
            }
        }
        (Grad::F32(g), Out::Bf16(o)) => {
            for ((((p, m), v), g), o) in pmv.zip(g.iter()).zip(o.iter_mut()) {
                *o = f32_to_bf16(one(c, p, m, v, *g));
            }
        }
        (Grad::Bf16(g), Out::None) => {
            for (((p, m), v), g) in pmv.zip(g.iter()) {
                one(c, p, m, v, bf16_to_f32(*g));
            }
        }
        (Grad::Bf16(g), Out::F32(o)) => {
            for ((((p, m), v), g), o) in pmv.zip(g.iter()).zip(o.iter_mut()) {
                *o = one(c, p, m, v, bf16_to_f32(*g));
            }
        }
        (Grad::Bf16(g), Out::Bf16(o)) => {
            for ((((p, m), v), g), o) in pmv.zip(g.iter()).zip(o.iter_mut()) {
                *o = f32_to_bf16(one(c, p, m, v, bf16_to_f32(*g)));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_adam_step_moves_each_weight_by_the_learning_rate_against_its_gradient() {
        // With bias correction, step one is -lr * g / (|g| + eps) = -lr * sign(g).
        let p = Tensor::from_slice(&[1.0f32, -1.0]).set_requires_grad(true);
        let loss = (&p * Tensor::from_slice(&[3.0f32, -0.5])).sum(tch::Kind::Float);
        loss.backward();
        let mut params = vec![p.shallow_clone()];
        let mut opt = Adam::new(&params, 0.1);
        opt.step(&mut params);
        let got: Vec<f32> = p.detach().try_into().unwrap();
        assert!(
            (got[0] - 0.9).abs() < 1e-6 && (got[1] - -0.9).abs() < 1e-6,
            "{got:?}"
        );
        let g: Vec<f32> = p.grad().try_into().unwrap();
        assert_eq!(g, vec![0.0, 0.0], "the step clears the gradient");
    }

    fn layer(vs: &tch::nn::VarStore) -> tch::nn::Linear {
        tch::nn::linear(vs.root() / "l", 700, 400, Default::default())
    }

    fn sorted(vs: &tch::nn::VarStore) -> Vec<Tensor> {
        let mut v: Vec<_> = vs.variables().into_iter().collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v.into_iter().map(|x| x.1).collect()
    }

    #[test]
    fn matches_libtorch_adam_over_several_steps() {
        use tch::nn::{Module, OptimizerConfig};
        tch::manual_seed(0);
        let vs = tch::nn::VarStore::new(tch::Device::Cpu);
        let lin = layer(&vs);
        let mut theirs = tch::nn::Adam::default().build(&vs, 0.01).unwrap();
        let mut mine_vs = tch::nn::VarStore::new(tch::Device::Cpu);
        let mine_lin = layer(&mine_vs);
        mine_vs.copy(&vs).unwrap();
        let mut params = sorted(&mine_vs);
        let mut mine = Adam::new(&params, 0.01);
        let theirs_sorted = sorted(&vs);
        for i in 0..6 {
            let x = Tensor::rand([4, 700], (tch::Kind::Float, tch::Device::Cpu)) + i as f64;
            theirs.zero_grad();
            lin.forward(&x).square().sum(tch::Kind::Float).backward();
            mine_lin
                .forward(&x)
                .square()
                .sum(tch::Kind::Float)
                .backward();
            // Both take libtorch's gradient: another test may change the process-wide thread
            // count between two backward passes, which sums a gradient in another order, and
            // Adam turns a near-zero gradient's last bits into a whole step of either sign.
            tch::no_grad(|| {
                for (m, t) in params.iter().zip(&theirs_sorted) {
                    m.grad().copy_(&t.grad());
                }
            });
            theirs.step();
            mine.step(&mut params);
        }
        for (name, t) in vs.variables() {
            let m = &mine_vs.variables()[&name];
            let diff = (&t - m).abs().max().double_value(&[]);
            assert!(diff < 1e-6, "{name} differs by {diff}");
        }
    }

    #[test]
    fn the_fused_pass_and_the_tensor_ops_agree_and_so_do_the_mixed_step_copies() {
        // The tensor-op form runs where a tensor is not a flat CPU slice: a transposed view
        // of the same values takes it.
        let g = Tensor::randn([64, 48], (Kind::Float, Device::Cpu));
        let p0 = Tensor::randn([64, 48], (Kind::Float, Device::Cpu));
        let run = |strided: bool| {
            let p = if strided { p0.t_copy().t_() } else { p0.copy() };
            let mut p = p.set_requires_grad(true);
            let mut adam = Adam::new(std::slice::from_ref(&p), 1e-3);
            if strided {
                adam.m = vec![Tensor::zeros([48, 64], (Kind::Float, Device::Cpu)).t_()];
            }
            for _ in 0..3 {
                (&p * &g).sum(Kind::Float).backward();
                adam.step(std::slice::from_mut(&mut p));
            }
            p.detach().contiguous()
        };
        let (fused, ops) = (run(false), run(true));
        let diff = (&fused - &ops).abs().max().double_value(&[]);
        assert!(diff < 1e-6, "fused and tensor-op Adam differ by {diff}");

        // Mixed: gradients from a bf16 copy update the f32 master; the copy gets the new weights.
        let mut master = vec![p0.copy()];
        let mut work = vec![p0.to_kind(Kind::BFloat16).set_requires_grad(true)];
        let mut adam = Adam::new(&master, 1e-3);
        let loss = (&work[0] * g.to_kind(Kind::BFloat16)).sum(Kind::Float);
        let grads = Tensor::run_backward(&[&loss], &work, false, false);
        assert_eq!(grads[0].kind(), Kind::BFloat16);
        adam.step_grads(&mut master, &grads, Some(&mut work));
        let want = master[0].to_kind(Kind::BFloat16);
        assert!(
            work[0].detach().equal(&want),
            "the bf16 copy is the master rounded as libtorch rounds"
        );
        // The same step in f32 from the bf16 gradient, by the tensor-op form.
        let mut p = p0.copy();
        // A transposed (non-contiguous) first moment sends this step down the tensor-op form.
        let (mut m, mut v) = (Tensor::zeros([48, 64], (Kind::Float, Device::Cpu)).t_(), p0.zeros_like());
        assert!(!m.is_contiguous());
        let mut once = Adam::new(std::slice::from_ref(&p), 1e-3);
        let c = once.coef();
        tch::no_grad(|| {
            apply(
                c,
                &mut p,
                &mut m,
                &mut v,
                &grads[0].to_kind(Kind::Float),
                None,
            )
        });
        let diff = (&p - &master[0]).abs().max().double_value(&[]);
        assert!(
            diff < 1e-7,
            "the mixed step moved the master as f32 Adam would, by {diff}"
        );
    }

    #[test]
    fn aliased_tensors_take_the_tensor_op_form_and_step_alike() {
        // A working copy that is the parameter itself (a shallow clone) overlaps it: the
        // fused pass would write through two aliasing slices, so the step takes the tensor
        // ops, and gives what a plain step gives.
        let p0 = Tensor::randn([300], (Kind::Float, Device::Cpu));
        let g = Tensor::randn([300], (Kind::Float, Device::Cpu));
        let mut plain = vec![p0.copy()];
        let mut a = Adam::new(&plain, 1e-2);
        a.step_grads(&mut plain, std::slice::from_ref(&g), None);
        let mut aliased = vec![p0.copy()];
        let mut work = vec![aliased[0].shallow_clone()];
        let mut b = Adam::new(&aliased, 1e-2);
        b.step_grads(&mut aliased, std::slice::from_ref(&g), Some(&mut work));
        let diff = (&plain[0] - &aliased[0]).abs().max().double_value(&[]);
        assert!(diff < 1e-7, "{diff}");
        assert!(!plain[0].equal(&p0));
        // An empty parameter is no step at all.
        let mut empty = vec![Tensor::zeros([0], (Kind::Float, Device::Cpu))];
        Adam::new(&empty, 1e-2).step_grads(&mut empty, &[Tensor::zeros([0], (Kind::Float, Device::Cpu))], None);
    }

    #[test]
    fn every_vector_level_gives_the_baselines_bits() {
        let levels = simd::available();
        if levels.len() < 2 {
            eprintln!("only the baseline here: nothing to compare");
            return;
        }
        // Not a multiple of any lane count, so every level runs its tail too.
        let n = 10_007;
        let draw = |k: u32| -> Vec<f32> { (0..n).map(|i| ((i as f32 * 0.37 + k as f32).sin() * 3.0).powi(3)).collect() };
        let c = Adam { lr: 1e-3, beta1: 0.9, beta2: 0.999, eps: 1e-8, t: 6, m: vec![], v: vec![] }.coef();
        let g = draw(1);
        let g16: Vec<u16> = g.iter().map(|&x| f32_to_bf16(x)).collect();
        for bf16_grad in [false, true] {
            for bf16_out in [false, true] {
                let run = |level: Simd| {
                    let (mut p, mut m, mut v) = (draw(2), draw(3), draw(4).iter().map(|x| x.abs()).collect::<Vec<f32>>());
                    let (mut o16, mut o32) = (vec![0u16; n], vec![0f32; n]);
                    let grad = if bf16_grad { Grad::Bf16(&g16) } else { Grad::F32(&g) };
                    let out = if bf16_out { Out::Bf16(&mut o16) } else { Out::F32(&mut o32) };
                    fused_at(level, c, &mut p, &mut m, &mut v, grad, out);
                    (bits_of(&p), bits_of(&m), bits_of(&v), o16, bits_of(&o32))
                };
                let base = run(Simd::Baseline);
                assert_ne!(base.0, bits_of(&draw(2)), "the step moved the weights");
                for &level in &levels[1..] {
                    assert!(run(level) == base, "{}: bf16 gradients {bf16_grad}, bf16 out {bf16_out}", level.name());
                }
            }
        }
    }

    fn bits_of(x: &[f32]) -> Vec<u32> {
        x.iter().map(|f| f.to_bits()).collect()
    }

    #[test]
    fn bf16_rounding_is_to_nearest_even() {
        for x in [
            1.0f32,
            -3.5,
            1.0 + 1.0 / 256.0,
            1.0 + 3.0 / 256.0,
            65504.0,
            1e-30,
            f32::INFINITY,
        ] {
            let theirs = Tensor::from_slice(&[x])
                .to_kind(Kind::BFloat16)
                .to_kind(Kind::Float)
                .double_value(&[0]) as f32;
            assert_eq!(bf16_to_f32(f32_to_bf16(x)), theirs, "{x}");
        }
        assert!(bf16_to_f32(f32_to_bf16(f32::NAN)).is_nan());
    }
}
