//! A one-row forward of the dueling MLP ([`Arch::Mlp`](crate::net::Arch::Mlp)) in plain
//! loops on the host.
//!
//! The built-in games act one row at a time: the learner chooses `a_t`, and the learned
//! attacker reads the learner's `Q_t(s_t)` and chooses its own action, every tick. For
//! their small MLPs libtorch spends most of such a forward in the overhead of its dozen
//! operator calls, not in the few tens of thousands of multiply-adds. [`HostMlp`] computes
//! the same function straight from the variables as they lie in memory: the flat f32 of a
//! Q snapshot (sorted variable-name order, [`HostMlp::split`]) or the network's own
//! variable tensors ([`host_slices`]). Nothing is copied into libtorch, so a snapshot that
//! is only read one row at a time is never loaded into a network at all.
//!
//! The same holds for the update of the smallest networks (catch's learner, its learned
//! attacker and `Q~`): [`HostMlp::td_grads`] gives the Double-DQN loss's gradients from
//! row-by-row forwards and their backward pass, and [`crate::dqn::Nets::update`] hands
//! them to the same Adam step ([`crate::dqn::HOST_UPDATE_MACS`] says up to which size).
//!
//! Its sums run in fixed orders without fused multiply-adds, so its results are the same
//! bits on every machine and at every vector level, [`crate::simd`] (with subnormals flushed, as every
//! process that trains sets them, [`common::fpenv`]): a one-row forward sums each output
//! in sixteen lanes and then the lanes in turn; an update's forwards add each input's
//! column of the transposed weight to the bias in input order, passing over inputs of 0
//! (so a weight that has become infinite or NaN shows there only where its input is not
//! 0). The two orders give one row other last bits, and both differ from libtorch's, whose
//! kernels the CPU picks.

use crate::simd::{self, Simd};
use tch::{Device, Kind, Tensor};

/// One linear layer: the indices of its weight `[out, inp]` and bias `[out]` among the
/// network's variables in sorted-name order.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Dense {
    w: usize,
    b: usize,
    out: usize,
    inp: usize,
}

/// A value or advantage head: an optional hidden layer (the attacker's, whose heads see
/// the info vector), then the output layer.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Head {
    hidden: Option<Dense>,
    out: Dense,
}

/// The layout of one dueling MLP's variables, read from their names and shapes.
#[derive(Debug, Clone, PartialEq)]
pub struct HostMlp {
    l1: Dense,
    l2: Dense,
    value: Head,
    adv: Head,
    /// Elements of each variable, in sorted-name order.
    lens: Vec<usize>,
    info_dim: usize,
}

impl HostMlp {
    /// The layout of the variables `names` (sorted) of shapes `shapes`, if they are exactly
    /// a dueling MLP of [`QNet`](crate::net::QNet)'s naming whose shapes fit together;
    /// `None` for any other network (the Nature CNN, say), which stays with libtorch.
    pub fn new(names: &[String], shapes: &[Vec<i64>]) -> Option<HostMlp> {
        if names.len() != shapes.len() {
            return None;
        }
        let find = |name: &str| names.iter().position(|n| n == name);
        let dim = |i: usize, d: usize| shapes[i].get(d).and_then(|&x| usize::try_from(x).ok());
        let dense = |layer: &str| -> Option<Dense> {
            let (w, b) = (find(&format!("{layer}.weight"))?, find(&format!("{layer}.bias"))?);
            let (out, inp) = (dim(w, 0)?, dim(w, 1)?);
            (shapes[w].len() == 2 && shapes[b] == [out as i64]).then_some(Dense { w, b, out, inp })
        };
        let (l1, l2) = (dense("l1")?, dense("l2")?);
        let head = |name: &str| -> Option<Head> {
            let hidden = if find(&format!("{name}_h.weight")).is_some() { Some(dense(&format!("{name}_h"))?) } else { None };
            Some(Head { hidden, out: dense(&format!("{name}_o"))? })
        };
        let (value, adv) = (head("value")?, head("adv")?);
        let features = |h: &Head| h.hidden.map_or(h.out.inp, |d| d.inp);
        let info_dim = features(&value).checked_sub(l2.out)?;
        let fits = [l1, l2, value.out, adv.out].iter().chain(value.hidden.iter()).chain(adv.hidden.iter()).all(|d| d.out > 0 && d.inp > 0)
            && l2.inp == l1.out
            && features(&adv) == features(&value)
            && [value, adv].iter().all(|h| h.hidden.is_none_or(|d| d.out == h.out.inp))
            && value.out.out == 1
            && value.hidden.is_some() == adv.hidden.is_some()
            && names.len() == 4 * 2 + 2 * value.hidden.is_some() as usize * 2;
        fits.then(|| HostMlp {
            l1,
            l2,
            value,
            adv,
            lens: shapes.iter().map(|s| s.iter().map(|&d| d as usize).product()).collect(),
            info_dim,
        })
    }

    /// The layout of `vs`'s variables.
    pub fn of(vs: &tch::nn::VarStore) -> Option<HostMlp> {
        let (names, vars) = crate::agent::sorted_vars(vs);
        HostMlp::new(&names, &vars.iter().map(|v| v.size()).collect::<Vec<_>>())
    }

    /// Inputs the trunk takes (the flattened observation).
    pub fn n_in(&self) -> usize {
        self.l1.inp
    }

    /// Length of the info vector the heads take (0: none).
    pub fn info_dim(&self) -> usize {
        self.info_dim
    }

    /// Number of actions.
    pub fn n_actions(&self) -> usize {
        self.adv.out.out
    }

    /// A flat snapshot's variables, as slices; `None` if it has another length.
    pub fn split<'a>(&self, flat: &'a [f32]) -> Option<Vec<&'a [f32]>> {
        if flat.len() != self.lens.iter().sum::<usize>() {
            return None;
        }
        let mut rest = flat;
        Some(
            self.lens
                .iter()
                .map(|&n| {
                    let (v, r) = rest.split_at(n);
                    rest = r;
                    v
                })
                .collect(),
        )
    }

    /// `Q(x, ·)` of one observation `x` (already scaled) with info vector `info` (empty
    /// without one), from the variables `vars` in sorted-name order; `None` if anything has
    /// another length than the layout.
    pub fn forward(&self, vars: &[&[f32]], x: &[f32], info: &[f32]) -> Option<Vec<f32>> {
        let fits = self.fits(vars) && x.len() == self.l1.inp && info.len() == self.info_dim;
        if !fits {
            return None;
        }
        Some(self.pass_at(simd::level(), vars, x, info).q)
    }

    /// [`HostMlp::pass`] without transposed weights at level `level`, or at the widest the
    /// CPU has if that is narrower ([`crate::simd`]: the same bits at every level).
    fn pass_at(&self, level: Simd, vars: &[&[f32]], x: &[f32], info: &[f32]) -> Pass {
        #[cfg(target_arch = "x86_64")]
        match simd::clamp(level) {
            // SAFETY: `clamp` keeps the level to what the CPU has, and each function is
            // compiled for exactly its level's features.
            Simd::Avx512 => return unsafe { pass_avx512(self, vars, x, info) },
            // SAFETY: as above.
            Simd::Avx2 => return unsafe { pass_avx2(self, vars, x, info) },
            Simd::Baseline => {}
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = level;
        self.pass(vars, None, x, info)
    }

    /// Every weight of `vars` transposed to `[inp, out]`, at its variable's index (the
    /// biases' entries empty).
    #[inline(always)]
    fn transposed(&self, vars: &[&[f32]]) -> Vec<Vec<f32>> {
        let mut t = vec![Vec::new(); vars.len()];
        for d in self.layers() {
            let (w, mut out) = (vars[d.w], vec![0f32; d.out * d.inp]);
            // Column k of the weight is row k of its transpose: strided reads, contiguous
            // writes (no index checks per element).
            for (k, o_row) in out.chunks_exact_mut(d.out).enumerate() {
                for (o, &v) in o_row.iter_mut().zip(w[k..].iter().step_by(d.inp)) {
                    *o = v;
                }
            }
            t[d.w] = out;
        }
        t
    }

    /// Every linear layer: the trunk's, then each head's.
    #[inline(always)]
    fn layers(&self) -> impl Iterator<Item = Dense> {
        let heads = [self.value, self.adv].into_iter().flat_map(|h| [h.hidden, Some(h.out)]).flatten();
        [self.l1, self.l2].into_iter().chain(heads)
    }

    /// Whether `vars` has the layout's variables.
    fn fits(&self, vars: &[&[f32]]) -> bool {
        vars.len() == self.lens.len() && vars.iter().zip(&self.lens).all(|(v, &n)| v.len() == n)
    }

    /// One row's forward, keeping what the backward pass needs.
    /// `t`, if given, holds the weights transposed ([`HostMlp::transposed`]): the form an
    /// update's many rows read fastest.
    #[inline(always)]
    fn pass(&self, vars: &[&[f32]], t: Option<&[Vec<f32>]>, x: &[f32], info: &[f32]) -> Pass {
        let mut p = Pass::default();
        self.pass_into(vars, t, x, info, &mut p);
        p
    }

    /// [`HostMlp::pass`] into `p`'s buffers, which an update reuses from row to row (the
    /// same operations in the same order: only the allocations go).
    #[inline(always)]
    fn pass_into(&self, vars: &[&[f32]], t: Option<&[Vec<f32>]>, x: &[f32], info: &[f32], p: &mut Pass) {
        layer(self.l1, vars, t, x, true, &mut p.h1);
        layer(self.l2, vars, t, &p.h1, true, &mut p.f);
        p.f.extend_from_slice(info);
        head(&self.value, vars, t, &p.f, &mut p.vh, &mut p.v);
        head(&self.adv, vars, t, &p.f, &mut p.ah, &mut p.q);
        let v = p.v[0];
        // libtorch's `v + a - mean(a)`, in that order.
        let mut sum = 0f32;
        for &ai in &p.q {
            sum += ai;
        }
        let mean = sum / p.q.len() as f32;
        for x in p.q.iter_mut() {
            *x = (v + *x) - mean;
        }
    }

    /// One Double-DQN step's gradients on the host, as [`crate::dqn::td_update`] takes them
    /// from libtorch: the MSE between `Q(s, a)` of the online variables `online` and
    /// `r + gamma (1 - done) Q_target(s', argmax_a Q_online(s', a))`, differentiated by
    /// every online variable. Returns the gradients (sorted-name order), the loss and the
    /// mean `Q(s, a)`; `None` if a length does not fit the layout.
    pub fn td_grads(&self, online: &[&[f32]], target: &[&[f32]], b: &HostBatch, gamma: f64) -> Option<(Vec<Vec<f32>>, f64, f64)> {
        let (n, n_in, n_info) = (b.rewards.len(), self.l1.inp, self.info_dim);
        let fits = self.fits(online)
            && self.fits(target)
            && n > 0
            && [b.obs.len(), b.next_obs.len()].iter().all(|&l| l == n * n_in)
            && [b.info.len(), b.next_info.len()].iter().all(|&l| l == n * n_info)
            && b.actions.len() == n
            && b.dones.len() == n
            && b.actions.iter().all(|&a| (a as usize) < self.n_actions() && a >= 0);
        if !fits {
            return None;
        }
        Some(self.grads_at(simd::level(), online, target, b, gamma))
    }

    /// [`HostMlp::grads_body`] at level `level`, or at the widest the CPU has if that is
    /// narrower, as [`HostMlp::pass_at`].
    fn grads_at(&self, level: Simd, online: &[&[f32]], target: &[&[f32]], b: &HostBatch, gamma: f64) -> (Vec<Vec<f32>>, f64, f64) {
        #[cfg(target_arch = "x86_64")]
        match simd::clamp(level) {
            // SAFETY: `clamp` keeps the level to what the CPU has, and each function is
            // compiled for exactly its level's features.
            Simd::Avx512 => return unsafe { grads_avx512(self, online, target, b, gamma) },
            // SAFETY: as above.
            Simd::Avx2 => return unsafe { grads_avx2(self, online, target, b, gamma) },
            Simd::Baseline => {}
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = level;
        self.grads_body(online, target, b, gamma)
    }

    /// [`HostMlp::td_grads`] once the lengths are checked.
    #[inline(always)]
    fn grads_body(&self, online: &[&[f32]], target: &[&[f32]], b: &HostBatch, gamma: f64) -> (Vec<Vec<f32>>, f64, f64) {
        let (n, n_in, n_info) = (b.rewards.len(), self.l1.inp, self.info_dim);
        let mut grads: Vec<Vec<f32>> = self.lens.iter().map(|&l| vec![0f32; l]).collect();
        let (mut loss, mut q_sum) = (0f32, 0f32);
        let (g32, a_n) = (gamma as f32, self.n_actions() as f32);
        let (t_online, t_target) = (self.transposed(online), self.transposed(target));
        let (t_online, t_target) = (Some(t_online.as_slice()), Some(t_target.as_slice()));
        let norm = 2.0 / n as f32;
        // Buffers reused from row to row. Each row's backward follows its own forwards (the
        // weights do not change within the update); the weights' gradients come after the
        // last row, from every row's layer inputs and output gradients, and still sum over
        // the rows in row order.
        let (mut next, mut p) = (Pass::default(), Pass::default());
        let mut rows = Rows { u: vec![Vec::new(); self.lens.len()], dz: vec![Vec::new(); self.lens.len()] };
        let (mut da, mut df, mut dh, mut du, mut dh2, mut dh1) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for r in 0..n {
            let (x2, i2) = (row(b.next_obs, r, n_in), row(b.next_info, r, n_info));
            self.pass_into(online, t_online, x2, i2, &mut next);
            let best = argmax(&next.q);
            self.pass_into(target, t_target, x2, i2, &mut next);
            let value = next.q[best];
            let y = b.rewards[r] + value * (1.0 - b.dones[r]) * g32;
            self.pass_into(online, t_online, row(b.obs, r, n_in), row(b.info, r, n_info), &mut p);
            let act = b.actions[r] as usize;
            let diff = p.q[act] - y;
            loss += diff * diff;
            q_sum += p.q[act];
            let g = norm * diff;
            // Through `v + a - mean(a)`: only Q(s, a) carries a gradient.
            da.clear();
            da.extend((0..self.n_actions()).map(|j| if j == act { g } else { 0.0 } - g / a_n));
            df.clear();
            df.resize(p.f.len(), 0f32);
            let dv = [g];
            for (h, d_out, hidden) in [(&self.value, &dv[..], &p.vh), (&self.adv, &da[..], &p.ah)] {
                match h.hidden {
                    Some(d) => {
                        back(h.out, online, hidden, d_out, &mut grads, true, &mut dh, &mut rows);
                        relu_back(&mut dh, hidden);
                        back(d, online, &p.f, &dh, &mut grads, true, &mut du, &mut rows);
                    }
                    None => back(h.out, online, &p.f, d_out, &mut grads, true, &mut du, &mut rows),
                }
                add(&mut df, &du);
            }
            let h2 = &p.f[..self.l2.out];
            dh2.clear();
            dh2.extend_from_slice(&df[..self.l2.out]);
            relu_back(&mut dh2, h2);
            back(self.l2, online, &p.h1, &dh2, &mut grads, true, &mut dh1, &mut rows);
            relu_back(&mut dh1, &p.h1);
            // The input needs no gradient.
            back(self.l1, online, row(b.obs, r, n_in), &dh1, &mut grads, false, &mut du, &mut rows);
        }
        for d in self.layers() {
            weight_grads(d, &rows, &mut grads, n);
        }
        (grads, (loss / n as f32) as f64, (q_sum / n as f32) as f64)
    }
}

/// What one row's forward keeps for the backward pass.
#[derive(Default)]
struct Pass {
    h1: Vec<f32>,
    /// The heads' input: the trunk's output, then the info vector.
    f: Vec<f32>,
    /// The value and advantage heads' hidden activations (empty without them).
    vh: Vec<f32>,
    ah: Vec<f32>,
    /// The value head's output.
    v: Vec<f32>,
    /// The advantage head's output, then `Q`.
    q: Vec<f32>,
}

/// A minibatch on the host, rows laid end to end: observations (scaled), info vectors
/// (empty without them), actions, rewards and done flags.
pub struct HostBatch<'a> {
    pub obs: &'a [f32],
    pub next_obs: &'a [f32],
    pub info: &'a [f32],
    pub next_info: &'a [f32],
    pub actions: &'a [i64],
    pub rewards: &'a [f32],
    pub dones: &'a [f32],
}

/// A head's output into `out` (and its hidden activations into `hidden`, emptied without
/// a hidden layer) of the features `f`.
#[inline(always)]
fn head(h: &Head, vars: &[&[f32]], t: Option<&[Vec<f32>]>, f: &[f32], hidden: &mut Vec<f32>, out: &mut Vec<f32>) {
    match h.hidden {
        Some(d) => {
            layer(d, vars, t, f, true, hidden);
            layer(h.out, vars, t, hidden, false, out);
        }
        None => {
            hidden.clear();
            layer(h.out, vars, t, f, false, out);
        }
    }
}

/// Layer `d` of `x` into `out`: from the transposed weights `t` where given ([`dense_t`]),
/// else from the variables ([`dense`]).
#[inline(always)]
fn layer(d: Dense, vars: &[&[f32]], t: Option<&[Vec<f32>]>, x: &[f32], relu: bool, out: &mut Vec<f32>) {
    match t {
        Some(t) => dense_t(d, &t[d.w], vars[d.b], x, relu, out),
        None => dense(d, vars, x, relu, out),
    }
}

/// [`dense`] from the weight transposed to `[inp, out]`: the bias, then each input's
/// column added in turn ([`accumulate`]: each output's sum in input order, with no sum
/// across lanes). An input of 0 adds nothing and is passed over (the built-in games'
/// observations and the relus' outputs are mostly 0).
#[inline(always)]
fn dense_t(d: Dense, wt: &[f32], b: &[f32], x: &[f32], relu: bool, out: &mut Vec<f32>) {
    out.clear();
    out.extend_from_slice(b);
    accumulate(out, &x[..d.inp], 1, wt, d.out);
    if relu {
        for o in out.iter_mut() {
            // NaN stays NaN, as in libtorch.
            if *o < 0.0 {
                *o = 0.0;
            }
        }
    }
}

/// Layer `d`'s backward for one row: writes the gradient of its input `u`, `W^T dz`, into
/// `du` (empty unless `input`), adds `dz` to its bias's gradient, and keeps `u` and `dz`
/// in `rows` for the weight's gradient ([`weight_grads`]).
#[inline(always)]
fn back(d: Dense, vars: &[&[f32]], u: &[f32], dz: &[f32], grads: &mut [Vec<f32>], input: bool, du: &mut Vec<f32>, rows: &mut Rows) {
    du.clear();
    if input {
        du.resize(d.inp, 0f32);
        accumulate(du, dz, 1, vars[d.w], d.inp);
    }
    for (x, &g) in grads[d.b].iter_mut().zip(dz) {
        *x += g;
    }
    rows.u[d.w].extend_from_slice(u);
    rows.dz[d.w].extend_from_slice(dz);
}

/// Every row's layer inputs `u` and output gradients `dz`, rows end to end, at the
/// index of the layer's weight: what the weights' gradients `sum_r dz_r u_r^T` need.
struct Rows {
    u: Vec<Vec<f32>>,
    dz: Vec<Vec<f32>>,
}

/// Layer `d`'s weight gradient from the `n` rows kept in `rows`: row `j` of it is
/// `sum_r dz_r[j] u_r`, summed in row order over the rows whose `dz_r[j]` is not 0 (the
/// order a row-by-row `+= dz u^T` has, so the same bits), each block of it in registers
/// across the rows.
#[inline(always)]
fn weight_grads(d: Dense, rows: &Rows, grads: &mut [Vec<f32>], n: usize) {
    let (u, dz) = (&rows.u[d.w], &rows.dz[d.w]);
    debug_assert_eq!((u.len(), dz.len()), (n * d.inp, n * d.out));
    for (j, gw) in grads[d.w].chunks_exact_mut(d.inp).enumerate().take(d.out) {
        accumulate(gw, &dz[j..], d.out, u, d.inp);
    }
}

/// `acc[i] += s[t * s_step] * m[t * m_step + i]` for `t` in order over the terms whose
/// scalar is not 0 (a 0 adds nothing and is passed over), for every `t` whose scalar lies
/// in `s` (`s.len()` divided by `s_step`, rounded up). Each element sums in term order, so how `acc` is cut into blocks changes no
/// bit. The terms that count are listed first, without a branch (a relu's zeros fall at
/// random, and a branch on each would be mispredicted half the time). Then the blocks (64,
/// 32, 16 and 8 wide) stay in registers across those terms, where a term-by-term `acc += s m`
/// loads and stores every element once a term; the last elements (fewer than 8) go term
/// by term.
#[inline(always)]
fn accumulate(acc: &mut [f32], s: &[f32], s_step: usize, m: &[f32], m_step: usize) {
    const CHUNK: usize = 128;
    let terms = s.len().div_ceil(s_step);
    let mut list = [0u32; CHUNK];
    // The terms a chunk at a time: each element still sums them in order.
    for t0 in (0..terms).step_by(CHUNK) {
        let mut k = 0;
        for t in t0..terms.min(t0 + CHUNK) {
            list[k] = t as u32;
            // NaN is not 0: it counts, as it would in the sum.
            k += (s[t * s_step] != 0.0) as usize;
        }
        let nz = &list[..k];
        let mut at = 0;
        at = blocks::<64>(acc, at, s, s_step, nz, m, m_step);
        at = blocks::<32>(acc, at, s, s_step, nz, m, m_step);
        at = blocks::<16>(acc, at, s, s_step, nz, m, m_step);
        at = blocks::<8>(acc, at, s, s_step, nz, m, m_step);
        let n = acc.len() - at;
        if n == 0 {
            continue;
        }
        let tail = &mut acc[at..];
        for &t in nz {
            let (st, r) = (s[t as usize * s_step], t as usize * m_step + at);
            for (a, &w) in tail.iter_mut().zip(&m[r..r + n]) {
                *a += st * w;
            }
        }
    }
}

/// [`accumulate`] over the whole blocks of `W` elements of `acc` from `at`, for the terms
/// `nz`; returns where the blocks end.
#[inline(always)]
fn blocks<const W: usize>(acc: &mut [f32], mut at: usize, s: &[f32], s_step: usize, nz: &[u32], m: &[f32], m_step: usize) -> usize {
    while at + W <= acc.len() {
        let block: &mut [f32; W] = (&mut acc[at..at + W]).try_into().expect("W elements");
        let mut a = *block;
        for &t in nz {
            let (st, r) = (s[t as usize * s_step], t as usize * m_step + at);
            let row: &[f32; W] = m[r..r + W].try_into().expect("W elements");
            for i in 0..W {
                a[i] += st * row[i];
            }
        }
        *block = a;
        at += W;
    }
    at
}

/// Row `r` of rows of width `w` laid end to end.
#[inline(always)]
fn row(x: &[f32], r: usize, w: usize) -> &[f32] {
    &x[r * w..(r + 1) * w]
}

/// A relu's backward: the gradient passes where its output was positive.
#[inline(always)]
fn relu_back(dz: &mut [f32], out: &[f32]) {
    for (g, &o) in dz.iter_mut().zip(out) {
        if !(o > 0.0) {
            *g = 0.0;
        }
    }
}

#[inline(always)]
fn add(acc: &mut [f32], x: &[f32]) {
    for (a, &b) in acc.iter_mut().zip(x) {
        *a += b;
    }
}

/// `relu(W x + b)` (or without the relu) of layer `d`.
#[inline(always)]
fn dense(d: Dense, vars: &[&[f32]], x: &[f32], relu: bool, out: &mut Vec<f32>) {
    let (w, b) = (vars[d.w], vars[d.b]);
    // Plain loops: a closure is a function of its own, which keeps the caller's AVX-512
    // only where LLVM inlines it.
    out.clear();
    out.resize(d.out, 0f32);
    for j in 0..d.out {
        let y = b[j] + dot_body(&w[j * d.inp..(j + 1) * d.inp], x);
        // NaN stays NaN, as in libtorch.
        out[j] = if relu && y < 0.0 { 0.0 } else { y };
    }
}

/// [`HostMlp::pass`] compiled for AVX-512: everything it calls is `#[inline(always)]`, so
/// its loops run sixteen lanes wide. The same operations in the same order (nothing is
/// fused into an FMA, and no sum is reordered), so the same bits. (A generic runner taking
/// a closure does not do this: LLVM left the closure out of line, at the baseline width.)
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn pass_avx512(h: &HostMlp, vars: &[&[f32]], x: &[f32], info: &[f32]) -> Pass {
    h.pass(vars, None, x, info)
}

/// [`HostMlp::grads_body`] compiled for AVX-512, as [`pass_avx512`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn grads_avx512(h: &HostMlp, online: &[&[f32]], target: &[&[f32]], b: &HostBatch, gamma: f64) -> (Vec<Vec<f32>>, f64, f64) {
    h.grads_body(online, target, b, gamma)
}

/// [`HostMlp::pass`] compiled for AVX2, as [`pass_avx512`]: eight lanes a vector step.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn pass_avx2(h: &HostMlp, vars: &[&[f32]], x: &[f32], info: &[f32]) -> Pass {
    h.pass(vars, None, x, info)
}

/// [`HostMlp::grads_body`] compiled for AVX2, as [`pass_avx512`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn grads_avx2(h: &HostMlp, online: &[&[f32]], target: &[&[f32]], b: &HostBatch, gamma: f64) -> (Vec<Vec<f32>>, f64, f64) {
    h.grads_body(online, target, b, gamma)
}

/// Sixteen lanes, then the lanes in turn and the tail: one order everywhere.
#[inline(always)]
fn dot_body(a: &[f32], b: &[f32]) -> f32 {
    const L: usize = 16;
    let mut acc = [0f32; L];
    let (ac, bc) = (a.chunks_exact(L), b.chunks_exact(L));
    let (ar, br) = (ac.remainder(), bc.remainder());
    for (x, y) in ac.zip(bc) {
        for k in 0..L {
            acc[k] += x[k] * y[k];
        }
    }
    let mut s = 0f32;
    for v in acc {
        s += v;
    }
    for (x, y) in ar.iter().zip(br) {
        s += x * y;
    }
    s
}

/// The f32 elements of `params`, each a contiguous CPU f32 tensor, as slices; `None` if
/// one is not.
///
/// # Safety
/// The slices borrow the tensor handles, not the memory behind them: other handles to the
/// same storage (a `VarStore`'s variables, say) can still write it. The caller must make
/// sure nothing writes or resizes these tensors while it holds the slices: read them
/// within one forward, on the thread that updates the tensors ([`crate::dqn::Nets::host_q`]).
pub unsafe fn host_slices(params: &[Tensor]) -> Option<Vec<&[f32]>> {
    params
        .iter()
        .map(|p| {
            (p.device() == Device::Cpu && p.kind() == Kind::Float && p.is_contiguous()).then(|| {
                let n = p.numel();
                if n == 0 {
                    return &[][..];
                }
                // SAFETY: `p` is a contiguous CPU f32 tensor of `n` elements, and the caller
                // keeps it unwritten while it holds the slice (this function's contract).
                unsafe { std::slice::from_raw_parts(p.data_ptr() as *const f32, n) }
            })
        })
        .collect()
}

/// The index of the largest value, the first of equals, a NaN counting as largest (as
/// libtorch's `argmax`); 0 for an empty slice.
pub fn argmax(q: &[f32]) -> usize {
    let mut best = 0;
    for (i, &v) in q.iter().enumerate().skip(1) {
        let b = q[best];
        if !b.is_nan() && (v > b || v.is_nan()) {
            best = i;
        }
    }
    best
}

/// Observation bytes scaled as [`ObsShape::input`](crate::agent::ObsShape::input) scales
/// them (divided by `divisor`).
pub fn scaled(bytes: &[u8], divisor: u32) -> Vec<f32> {
    let mut out = Vec::with_capacity(bytes.len());
    scale_into(bytes, divisor, &mut out);
    out
}

/// [`scaled`] appended to `out`.
pub fn scale_into(bytes: &[u8], divisor: u32, out: &mut Vec<f32>) {
    let d = divisor as f32;
    out.extend(bytes.iter().map(|&b| b as f32 / d));
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::{with_torch_generator, Arch, QNet};
    use tch::nn;

    fn net(info_dim: i64, seed: i64) -> (nn::VarStore, QNet) {
        let vs = nn::VarStore::new(Device::Cpu);
        let q = with_torch_generator(Some(seed), || QNet::with_info(&vs.root(), Arch::Mlp, [2, 5, 3], info_dim, 4, 24));
        (vs, q)
    }

    fn inputs(n: usize, scale: f32, shift: usize) -> Vec<f32> {
        (0..n).map(|i| (((i + shift) * 7919) % 255) as f32 / 255.0 * scale - 0.3).collect()
    }

    /// Largest difference between the host forward and libtorch's, relative to 1 + |Q|
    /// (the dueling sum cancels: a small Q carries its terms' rounding).
    fn gap(info_dim: i64, seed: i64) -> f32 {
        let (vs, q) = net(info_dim, seed);
        let host = HostMlp::of(&vs).expect("an MLP's layout");
        assert_eq!((host.n_in(), host.info_dim(), host.n_actions()), (30, info_dim as usize, 4));
        let (_, params) = crate::agent::sorted_vars(&vs);
        // SAFETY: nothing writes the variables in this test.
        let vars = unsafe { host_slices(&params) }.expect("CPU f32 variables");
        let mut worst = 0f32;
        for shift in 0..5 {
            let x = inputs(30, 1.0, shift);
            let info = inputs(info_dim as usize, 3.0, shift + 11);
            let got = host.forward(&vars, &x, &info).expect("lengths fit");
            let xt = Tensor::from_slice(&x).view([1, 2, 5, 3]);
            let want = tch::no_grad(|| {
                if info_dim > 0 {
                    q.forward_info(&xt, &Tensor::from_slice(&info).view([1, info_dim]))
                } else {
                    q.forward(&xt)
                }
            });
            let want: Vec<f32> = want.flatten(0, -1).try_into().unwrap();
            for (g, w) in got.iter().zip(&want) {
                worst = worst.max((g - w).abs() / (1.0 + w.abs()));
            }
        }
        worst
    }

    #[test]
    fn the_host_forward_is_libtorchs_within_rounding_with_and_without_info() {
        for (info, seed) in [(0, 1), (0, 2), (9, 3), (9, 4)] {
            let g = gap(info, seed);
            assert!(g < 1e-5, "info {info}, seed {seed}: relative gap {g}");
        }
    }

    #[test]
    fn a_flat_snapshot_splits_into_the_variables_and_gives_the_same_q() {
        let (vs, _) = net(0, 5);
        let host = HostMlp::of(&vs).unwrap();
        let (_, params) = crate::agent::sorted_vars(&vs);
        let flat: Vec<f32> = params.iter().flat_map(|p| Vec::<f32>::try_from(p.view([-1])).unwrap()).collect();
        let x = inputs(30, 1.0, 2);
        let from_flat = host.forward(&host.split(&flat).unwrap(), &x, &[]).unwrap();
        // SAFETY: nothing writes the variables in this test.
        let from_tensors = host.forward(&unsafe { host_slices(&params) }.unwrap(), &x, &[]).unwrap();
        assert_eq!(from_flat, from_tensors);
        assert!(host.split(&flat[1..]).is_none(), "a snapshot one weight short");
        assert!(host.forward(&host.split(&flat).unwrap(), &x[1..], &[]).is_none(), "an observation one input short");
        assert!(host.forward(&host.split(&flat).unwrap(), &x, &[0.0]).is_none(), "an info vector it does not take");
    }

    #[test]
    fn scaled_bytes_are_the_bits_of_the_training_inputs_libtorch_makes() {
        // The host update's rows and the tensors' must be one input: every byte at every
        // divisor a game could name.
        let bytes: Vec<u8> = (0..=255).collect();
        for divisor in 1..=256u32 {
            let shape = crate::agent::ObsShape { frame: [1, 16, 16], stack: 1, num_actions: 2, divisor };
            let want: Vec<f32> = shape.input(&bytes, 1).flatten(0, -1).try_into().unwrap();
            let mut got = vec![7.0];
            scale_into(&bytes, divisor, &mut got);
            assert_eq!(got[0], 7.0, "appended, not overwritten");
            assert_eq!(got[1..].iter().map(|v| v.to_bits()).collect::<Vec<_>>(), want.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), "divisor {divisor}");
        }
    }

    #[test]
    fn argmax_takes_the_first_of_equals_and_a_nan_as_libtorch_does() {
        for q in [vec![1.0f32, 3.0, 3.0, 2.0], vec![0.0, -1.0], vec![2.0, f32::NAN, 5.0, f32::NAN], vec![-0.0, 0.0], vec![7.0]] {
            let want = Tensor::from_slice(&q).argmax(0, false).int64_value(&[]) as usize;
            assert_eq!(argmax(&q), want, "{q:?}");
        }
    }

    #[test]
    fn the_nature_cnn_has_no_host_layout() {
        let vs = nn::VarStore::new(Device::Cpu);
        let _q = QNet::new(&vs.root(), Arch::NatureCnn, [4, 84, 84], 6, 0);
        assert!(HostMlp::of(&vs).is_none());
    }

    #[test]
    fn every_vector_level_gives_the_baselines_bits() {
        let levels = simd::available();
        if levels.len() < 2 {
            eprintln!("only the baseline here: nothing to compare");
            return;
        }
        let bits = |q: &[f32]| q.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        // The one-row forward's dot products at lengths around the lane counts.
        for n in [1, 7, 8, 9, 15, 16, 17, 64, 100, 257] {
            let vs = nn::VarStore::new(Device::Cpu);
            let _q = with_torch_generator(Some(n as i64), || QNet::with_info(&vs.root(), Arch::Mlp, [1, 1, n], 0, 3, 8));
            let host = HostMlp::of(&vs).unwrap();
            let (_, params) = crate::agent::sorted_vars(&vs);
            // SAFETY: nothing writes the variables in this test.
            let vars = unsafe { host_slices(&params) }.unwrap();
            let x = inputs(n as usize, 1.0, 2);
            let base = host.pass_at(Simd::Baseline, &vars, &x, &[]).q;
            for &level in &levels[1..] {
                assert_eq!(bits(&host.pass_at(level, &vars, &x, &[]).q), bits(&base), "{}, length {n}", level.name());
            }
        }
        let (vs, _) = net(9, 6);
        let host = HostMlp::of(&vs).unwrap();
        let (_, params) = crate::agent::sorted_vars(&vs);
        // SAFETY: nothing writes the variables in this test.
        let vars = unsafe { host_slices(&params) }.unwrap();
        let rows = 8;
        let (x, x2, info, info2) = (inputs(30 * rows, 1.0, 0), inputs(30 * rows, 1.0, 4), inputs(9 * rows, 2.0, 1), inputs(9 * rows, 2.0, 2));
        let actions: Vec<i64> = (0..rows as i64).map(|r| r % 4).collect();
        let (rewards, dones) = (vec![1.0, 0.0, -1.0, 0.0, 1.0, 0.0, 0.0, -1.0], vec![0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0]);
        let b = HostBatch { obs: &x, next_obs: &x2, info: &info, next_info: &info2, actions: &actions, rewards: &rewards, dones: &dones };
        let all_bits = |g: &[Vec<f32>]| g.iter().flatten().map(|v| v.to_bits()).collect::<Vec<_>>();
        let (q, g) = (host.pass_at(Simd::Baseline, &vars, &x[..30], &info[..9]).q, host.grads_at(Simd::Baseline, &vars, &vars, &b, 0.9));
        assert!(g.0.iter().flatten().any(|&v| v != 0.0), "some gradient is not 0");
        for &level in &levels[1..] {
            let (fast_q, fast_g) = (host.pass_at(level, &vars, &x[..30], &info[..9]).q, host.grads_at(level, &vars, &vars, &b, 0.9));
            assert_eq!(bits(&fast_q), bits(&q), "{}: forward with info", level.name());
            assert_eq!(all_bits(&fast_g.0), all_bits(&g.0), "{}: gradients", level.name());
            assert_eq!((fast_g.1.to_bits(), fast_g.2.to_bits()), (g.1.to_bits(), g.2.to_bits()), "{}: loss and mean Q", level.name());
        }
    }

    /// One layer of [`reference_grads`]: the bias, then each input that is not 0 times its
    /// column of the weight, in input order.
    fn reference_layer(d: Dense, vars: &[&[f32]], x: &[f32], relu: bool) -> Vec<f32> {
        let (w, mut out) = (vars[d.w], vars[d.b].to_vec());
        for (k, &xk) in x.iter().enumerate() {
            if xk != 0.0 {
                for (o, y) in out.iter_mut().enumerate() {
                    *y += xk * w[o * d.inp + k];
                }
            }
        }
        if relu {
            out.iter_mut().filter(|y| **y < 0.0).for_each(|y| *y = 0.0);
        }
        out
    }

    /// One layer's backward in [`reference_grads`], a row at a time: adds `dz u^T` and `dz`
    /// to the gradients and returns `W^T dz`, over the outputs whose `dz` is not 0.
    fn reference_back(d: Dense, vars: &[&[f32]], u: &[f32], dz: &[f32], grads: &mut [Vec<f32>]) -> Vec<f32> {
        let mut du = vec![0f32; d.inp];
        for (j, &g) in dz.iter().enumerate().filter(|(_, g)| **g != 0.0) {
            for k in 0..d.inp {
                du[k] += vars[d.w][j * d.inp + k] * g;
                grads[d.w][j * d.inp + k] += g * u[k];
            }
        }
        for (x, &g) in grads[d.b].iter_mut().zip(dz) {
            *x += g;
        }
        du
    }

    /// The Double-DQN gradients of [`HostMlp::td_grads`] the plain way: each row's
    /// forwards and backward in turn, every sum term by term in the order its doc gives.
    fn reference_grads(h: &HostMlp, online: &[&[f32]], target: &[&[f32]], b: &HostBatch, gamma: f32) -> (Vec<Vec<f32>>, f32, f32) {
        let (n, n_in, n_info) = (b.rewards.len(), h.l1.inp, h.info_dim);
        let forward = |vars: &[&[f32]], x: &[f32], info: &[f32]| {
            let h1 = reference_layer(h.l1, vars, x, true);
            let mut f = reference_layer(h.l2, vars, &h1, true);
            f.extend_from_slice(info);
            let head = |hd: &Head| match hd.hidden {
                Some(d) => {
                    let hidden = reference_layer(d, vars, &f, true);
                    (reference_layer(hd.out, vars, &hidden, false), hidden)
                }
                None => (reference_layer(hd.out, vars, &f, false), Vec::new()),
            };
            let ((v, vh), (a, ah)) = (head(&h.value), head(&h.adv));
            let mean = a.iter().fold(0f32, |s, x| s + x) / a.len() as f32;
            let q: Vec<f32> = a.iter().map(|x| (v[0] + x) - mean).collect();
            (q, h1, f, vh, ah)
        };
        let mut grads: Vec<Vec<f32>> = h.lens.iter().map(|&l| vec![0f32; l]).collect();
        let (mut loss, mut q_sum, a_n) = (0f32, 0f32, h.n_actions() as f32);
        for r in 0..n {
            let (x2, i2) = (row(b.next_obs, r, n_in), row(b.next_info, r, n_info));
            let best = argmax(&forward(online, x2, i2).0);
            let y = b.rewards[r] + forward(target, x2, i2).0[best] * (1.0 - b.dones[r]) * gamma;
            let (q, h1, f, vh, ah) = forward(online, row(b.obs, r, n_in), row(b.info, r, n_info));
            let act = b.actions[r] as usize;
            let diff = q[act] - y;
            loss += diff * diff;
            q_sum += q[act];
            let g = 2.0 / n as f32 * diff;
            let da: Vec<f32> = (0..h.n_actions()).map(|j| if j == act { g } else { 0.0 } - g / a_n).collect();
            let mut df = vec![0f32; f.len()];
            for (hd, d_out, hidden) in [(&h.value, vec![g], &vh), (&h.adv, da, &ah)] {
                let du = match hd.hidden {
                    Some(d) => {
                        let mut dh = reference_back(hd.out, online, hidden, &d_out, &mut grads);
                        relu_back(&mut dh, hidden);
                        reference_back(d, online, &f, &dh, &mut grads)
                    }
                    None => reference_back(hd.out, online, &f, &d_out, &mut grads),
                };
                df.iter_mut().zip(&du).for_each(|(a, b)| *a += b);
            }
            let mut dh2 = df[..h.l2.out].to_vec();
            relu_back(&mut dh2, &f[..h.l2.out]);
            let mut dh1 = reference_back(h.l2, online, &h1, &dh2, &mut grads);
            relu_back(&mut dh1, &h1);
            reference_back(h.l1, online, row(b.obs, r, n_in), &dh1, &mut grads);
        }
        (grads, loss / n as f32, q_sum / n as f32)
    }

    #[test]
    fn the_update_gives_the_bits_of_its_sums_taken_row_by_row() {
        // The learned attacker's shape (hidden heads over an info vector) and a plain one;
        // observations mostly 0, as the games' are; more rows than one chunk of terms.
        for (info_dim, hidden, rows, seed) in [(23usize, 64i64, 130usize, 7i64), (0, 64, 32, 8), (5, 8, 3, 9)] {
            let build = |s: i64| {
                let vs = nn::VarStore::new(Device::Cpu);
                let _q = with_torch_generator(Some(s), || QNet::with_info(&vs.root(), Arch::Mlp, [1, 10, 5], info_dim as i64, 9, hidden));
                vs
            };
            let (vs, tvs) = (build(seed), build(seed + 100));
            let host = HostMlp::of(&vs).unwrap();
            let ((_, p), (_, tp)) = (crate::agent::sorted_vars(&vs), crate::agent::sorted_vars(&tvs));
            // SAFETY: nothing writes the variables in this test.
            let (vars, tvars) = unsafe { (host_slices(&p).unwrap(), host_slices(&tp).unwrap()) };
            let sparse = |n: usize, shift: usize| -> Vec<f32> { inputs(n, 1.0, shift).into_iter().enumerate().map(|(i, v)| if (i + shift) % 4 == 0 { v } else { 0.0 }).collect() };
            let (x, x2) = (sparse(50 * rows, 0), sparse(50 * rows, 3));
            let (info, info2) = (inputs(info_dim * rows, 2.0, 1), inputs(info_dim * rows, 2.0, 5));
            let actions: Vec<i64> = (0..rows as i64).map(|r| (r * 5) % 9).collect();
            let rewards: Vec<f32> = (0..rows).map(|r| [1.0, 0.0, -1.0, 0.0, 0.0][r % 5]).collect();
            let dones: Vec<f32> = (0..rows).map(|r| (r % 7 == 3) as u8 as f32).collect();
            let b = HostBatch { obs: &x, next_obs: &x2, info: &info, next_info: &info2, actions: &actions, rewards: &rewards, dones: &dones };
            let (want, loss, q) = reference_grads(&host, &vars, &tvars, &b, 0.99);
            assert!(want.iter().flatten().filter(|&&v| v != 0.0).count() > want.iter().map(Vec::len).sum::<usize>() / 4, "most gradients are not 0");
            let all_bits = |g: &[Vec<f32>]| g.iter().flatten().map(|v| v.to_bits()).collect::<Vec<_>>();
            for level in simd::available() {
                let got = host.grads_at(level, &vars, &tvars, &b, 0.99);
                assert_eq!(all_bits(&got.0), all_bits(&want), "{}: info {info_dim}, {rows} rows", level.name());
                assert_eq!((got.1, got.2), ((loss as f64), (q as f64)), "{}: loss and mean Q", level.name());
            }
        }
    }
}
