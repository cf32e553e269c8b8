//! Execution of a [`Program`] over many rows at once.
//!
//! A register holds one `f64` per row: `NB` blocks of [`B`] lanes, rows
//! padded to whole blocks, with `NB` a compile-time constant so that the work
//! on one register is straight-line vector code. A program is a list of
//! *batches*: one kernel applied to many independent argument sets (nodes of
//! the same depth in the tape that use the same operation). A batch costs one
//! dispatch and each of its members a few loads of register numbers, so
//! interpretation costs little next to the arithmetic. Every lane runs the
//! same operations in the same order as a single row would: results do not
//! depend on how many rows are evaluated together.

use super::eval::{Code, specialize, step};
use crate::base::trig;
use crate::lang::ir::{Op1, Op2};
use num_dual::Dual64;

/// Lanes per block (one AVX register, two SSE registers).
pub const B: usize = 4;

/// Most blocks per register.
pub const MAX_BLOCKS: usize = 8;

/// One block of lanes, aligned so that vector loads and stores of a block
/// never straddle cache lines.
#[derive(Debug, Clone, Copy, PartialEq)]
#[repr(C, align(32))]
pub struct Block(pub [f64; B]);

impl std::ops::Deref for Block {
    type Target = [f64; B];
    fn deref(&self) -> &[f64; B] {
        &self.0
    }
}

impl std::ops::DerefMut for Block {
    fn deref_mut(&mut self) -> &mut [f64; B] {
        &mut self.0
    }
}

/// What a batch computes for each of its [`Args`]. Registers are in three
/// files: values, partials and tangents.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Kernel {
    /// `value[out] = code(value[a], value[b])`.
    Value(Code),
    /// The same, plus d out / d a into `partial[p]` and, for a binary
    /// operation, d out / d b into `partial[p + 1]`: num-dual with a unit
    /// seed on that operand.
    Partials(Code),
    /// `value[out], value[b] = sin_cos(value[a])`.
    SinCos,
    /// The same, plus their derivatives into `partial[p]`, `partial[p + 1]`.
    SinCosPartials,
    /// `tangent[out] = eps(code(dual(value[a], tangent[ta]), dual(value[b],
    /// tangent[tb])))`; a passive operand's tangent is not read.
    Dual(Code),
    /// `tangent[out] = partial[p] * tangent[ta]`.
    Scale,
    /// `tangent[out] = partial[p] * tangent[ta] + partial[p + 1] * tangent[tb]`.
    Sum,
}

/// Register numbers of one kernel application; unused fields are 0. `out`
/// is above the registers read from the same file.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Args {
    pub out: u32,
    pub a: u32,
    pub b: u32,
    pub ta: u32,
    pub tb: u32,
    pub p: u32,
}

/// Batches of kernel applications, in an order that respects data flow.
#[derive(Debug, Clone, Default)]
pub struct Program {
    batches: Vec<(Kernel, u32, u32)>,
    args: Vec<Args>,
}

/// The three register files.
pub struct Regs<'a, const NB: usize> {
    pub values: &'a mut [[Block; NB]],
    pub partials: &'a mut [[Block; NB]],
    pub tangents: &'a mut [[Block; NB]],
}

impl Program {
    /// Builds a program from instructions tagged with their depth, where
    /// an instruction reads only results of smaller depth. Batches follow
    /// depth; within a depth, kernels come in order of first use.
    pub fn new(insts: &[(u32, Kernel, Args)]) -> Program {
        let mut order: Vec<usize> = (0..insts.len()).collect();
        order.sort_by_key(|i| insts[*i].0);
        let mut p = Program::default();
        for level in order.chunk_by(|i, j| insts[*i].0 == insts[*j].0) {
            let mut kernels: Vec<Kernel> = Vec::new();
            for i in level {
                if !kernels.contains(&insts[*i].1) {
                    kernels.push(insts[*i].1);
                }
            }
            for k in kernels {
                let first = p.args.len() as u32;
                p.args.extend(level.iter().filter(|i| insts[**i].1 == k).map(|i| insts[*i].2));
                p.batches.push((k, first, p.args.len() as u32));
            }
        }
        p
    }

    /// Number of batches (dispatches).
    pub fn n_batches(&self) -> usize {
        self.batches.len()
    }

    /// Runs the program. The first `n` lanes of each register are rows; the
    /// others repeat the last row.
    #[inline(always)]
    pub fn run<const NB: usize>(&self, regs: &mut Regs<NB>, n: usize) {
        for (kernel, first, end) in &self.batches {
            let args = &self.args[*first as usize..*end as usize];
            match *kernel {
                Kernel::Value(code) => specialize!(code, c => value(c, args, regs.values)),
                Kernel::Partials(code) => match code {
                    // The ones the arithmetic of a model is made of, as
                    // literals: whole blocks, which vectorise.
                    Code::U(Op1::Sqrt) => partial_blocks(Code::U(Op1::Sqrt), args, regs),
                    Code::U(Op1::Recip) => partial_blocks(Code::U(Op1::Recip), args, regs),
                    Code::AA(Op2::Div) => partial_blocks(Code::AA(Op2::Div), args, regs),
                    Code::AP(Op2::Div) => partial_blocks(Code::AP(Op2::Div), args, regs),
                    Code::PA(Op2::Div) => partial_blocks(Code::PA(Op2::Div), args, regs),
                    code => partials(code, args, regs, n),
                },
                Kernel::SinCos => sines(args, regs, false),
                Kernel::SinCosPartials => sines(args, regs, true),
                Kernel::Dual(code) => specialize!(code, c => dual(c, args, regs)),
                Kernel::Scale => scale(args, regs),
                Kernel::Sum => sum(args, regs),
            }
        }
    }
}

/// Register `out` for writing and the registers below it for reading.
#[inline(always)]
fn split<T>(file: &mut [T], out: u32) -> (&[T], &mut T) {
    let (lo, hi) = file.split_at_mut(out as usize);
    (lo, &mut hi[0])
}

/// Lane `l` of a register.
#[inline(always)]
fn lane<const NB: usize>(r: &mut [Block; NB], l: usize) -> &mut f64 {
    &mut r[l / B][l % B]
}

/// Fills the padding lanes after the first `n` with lane `n - 1`.
#[inline(always)]
fn pad<const NB: usize>(r: &mut [Block; NB], n: usize) {
    let last = *lane(r, n - 1);
    for l in n..NB * B {
        *lane(r, l) = last;
    }
}

// The kernels are plain loops in always-inlined functions, so that a literal
// `code` from `specialize!` reaches `step` and its match folds, and so that
// they are compiled for the vector extension of their caller. Operands are
// copied block by block before the result is written.

#[inline(always)]
fn value<const NB: usize>(code: Code, args: &[Args], values: &mut [[Block; NB]]) {
    for a in args {
        let (lo, r) = split(values, a.out);
        let (x, y) = (&lo[a.a as usize], &lo[a.b as usize]);
        for i in 0..NB {
            let (x, y) = (x[i], y[i]);
            let mut v = [0.0; B];
            for l in 0..B {
                v[l] = step(code, x[l], y[l], x[l], y[l]);
            }
            r[i] = Block(v);
        }
    }
}

/// The operands, result and partials (the second only for a binary
/// operation) of one application of a partials kernel.
#[allow(clippy::type_complexity)]
#[inline(always)]
fn partial_regs<'r, const NB: usize>(
    regs: &'r mut Regs<NB>,
    a: &Args,
    binary: bool,
) -> (&'r [Block; NB], &'r [Block; NB], &'r mut [Block; NB], &'r mut [Block; NB], Option<&'r mut [Block; NB]>) {
    let (lo, r) = split(regs.values, a.out);
    let (x, y) = (&lo[a.a as usize], &lo[a.b as usize]);
    let (pa, pb) = regs.partials[a.p as usize..].split_at_mut(1);
    (x, y, r, &mut pa[0], pb.first_mut().filter(|_| binary))
}

/// Values and partials of the operations that are not re-evaluated in the
/// tangent passes (transcendental or rare), on rows only.
#[inline(always)]
fn partials<const NB: usize>(code: Code, args: &[Args], regs: &mut Regs<NB>, n: usize) {
    let binary = !matches!(code, Code::U(_));
    for a in args {
        let (x, y, r, pa, pb) = partial_regs(regs, a, binary);
        for l in 0..n {
            let (x, y) = (x[l / B][l % B], y[l / B][l % B]);
            *lane(r, l) = step(code, x, y, x, y);
            *lane(pa, l) = step(code, Dual64::new(x, 1.0), Dual64::new(y, 0.0), x, y).eps;
        }
        pad(r, n);
        pad(pa, n);
        if let Some(pb) = pb {
            for l in 0..n {
                let (x, y) = (x[l / B][l % B], y[l / B][l % B]);
                *lane(pb, l) = step(code, Dual64::new(x, 0.0), Dual64::new(y, 1.0), x, y).eps;
            }
            pad(pb, n);
        }
    }
}

/// [`partials`] on whole blocks, for a literal `code` whose inlined
/// [`step`] folds to a few IEEE operations (the compiler then vectorises
/// them: the same operations, lane by lane, so the same bits). Padding
/// lanes hold the last row's operands, so they get its values, as [`pad`]
/// would give them.
#[inline(always)]
fn partial_blocks<const NB: usize>(code: Code, args: &[Args], regs: &mut Regs<NB>) {
    let binary = !matches!(code, Code::U(_));
    for a in args {
        let (x, y, r, pa, pb) = partial_regs(regs, a, binary);
        for i in 0..NB {
            let (x, y) = (x[i], y[i]);
            let (mut v, mut d) = ([0.0; B], [0.0; B]);
            for l in 0..B {
                v[l] = step(code, x[l], y[l], x[l], y[l]);
                d[l] = step(code, Dual64::new(x[l], 1.0), Dual64::new(y[l], 0.0), x[l], y[l]).eps;
            }
            (r[i], pa[i]) = (Block(v), Block(d));
        }
        if let Some(pb) = pb {
            for i in 0..NB {
                let (x, y) = (x[i], y[i]);
                let mut d = [0.0; B];
                for l in 0..B {
                    d[l] = step(code, Dual64::new(x[l], 0.0), Dual64::new(y[l], 1.0), x[l], y[l]).eps;
                }
                pb[i] = Block(d);
            }
        }
    }
}

/// Sine and cosine pairs, on rows only; with derivatives if `derive`. The
/// values are then the real parts of the duals (bitwise the `f64` ones: unit
/// test in `eval`).
#[inline(always)]
fn sines<const NB: usize>(args: &[Args], regs: &mut Regs<NB>, derive: bool) {
    for a in args {
        let (x, s, c) = sin_cos_regs(regs.values, a);
        // Whole blocks: padding lanes hold the last row's operand, so they
        // get its values.
        for i in 0..NB {
            trig::sin_cos_lanes(&x[i].0, &mut s[i].0, &mut c[i].0);
        }
        if derive {
            // What `sin_cos` of a dual seeded with 1 gives: (cos, -sin).
            let (ds, dc) = regs.partials[a.p as usize..].split_at_mut(1);
            for i in 0..NB {
                ds[0][i] = c[i];
                dc[0][i] = Block(s[i].0.map(|v| -v));
            }
        }
    }
}

/// The operand, sine and cosine registers of a [`Kernel::SinCos`].
#[inline(always)]
fn sin_cos_regs<'v, const NB: usize>(
    values: &'v mut [[Block; NB]],
    a: &Args,
) -> (&'v [Block; NB], &'v mut [Block; NB], &'v mut [Block; NB]) {
    let (first, second) = (a.out.min(a.b), a.out.max(a.b));
    let (lo, hi) = values.split_at_mut(second as usize);
    let (lo, first_reg) = split(lo, first);
    let x = &lo[a.a as usize];
    if a.out < a.b { (x, first_reg, &mut hi[0]) } else { (x, &mut hi[0], first_reg) }
}

#[inline(always)]
fn dual<const NB: usize>(code: Code, args: &[Args], regs: &mut Regs<NB>) {
    for a in args {
        let (x, y) = (&regs.values[a.a as usize], &regs.values[a.b as usize]);
        let (lo, r) = split(regs.tangents, a.out);
        let (tx, ty) = (&lo[a.ta as usize], &lo[a.tb as usize]);
        for i in 0..NB {
            let (x, y, tx, ty) = (x[i], y[i], tx[i], ty[i]);
            let mut v = [0.0; B];
            for l in 0..B {
                v[l] = step(code, Dual64::new(x[l], tx[l]), Dual64::new(y[l], ty[l]), x[l], y[l]).eps;
            }
            r[i] = Block(v);
        }
    }
}

#[inline(always)]
fn scale<const NB: usize>(args: &[Args], regs: &mut Regs<NB>) {
    for a in args {
        let p = &regs.partials[a.p as usize];
        let (lo, r) = split(regs.tangents, a.out);
        let t = &lo[a.ta as usize];
        for i in 0..NB {
            let (p, t) = (p[i], t[i]);
            let mut v = [0.0; B];
            for l in 0..B {
                v[l] = p[l] * t[l];
            }
            r[i] = Block(v);
        }
    }
}

#[inline(always)]
fn sum<const NB: usize>(args: &[Args], regs: &mut Regs<NB>) {
    for a in args {
        let (pa, pb) = (&regs.partials[a.p as usize], &regs.partials[a.p as usize + 1]);
        let (lo, r) = split(regs.tangents, a.out);
        let (ta, tb) = (&lo[a.ta as usize], &lo[a.tb as usize]);
        for i in 0..NB {
            let (pa, pb, ta, tb) = (pa[i], pb[i], ta[i], tb[i]);
            let mut v = [0.0; B];
            for l in 0..B {
                v[l] = pa[l] * ta[l] + pb[l] * tb[l];
            }
            r[i] = Block(v);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The whole-block kernel of a literal code gives what the lane-by-lane
    /// one gives, bit for bit, padding lanes included: the same IEEE
    /// operations on the same operands (first principles; operands include
    /// signed zeros, a negative, an infinity and a NaN).
    #[test]
    fn partial_blocks_are_the_lane_by_lane_partials() {
        const NB: usize = 2;
        let xs = [2.0, 0.25, -0.0, 0.0, -3.0, f64::INFINITY, 1e-300, 7.5];
        let ys = [3.0, -0.5, 0.0, 1.0, f64::NAN, 2.0, 1e300, -7.5];
        let codes =
            [Code::U(Op1::Sqrt), Code::U(Op1::Recip), Code::AA(Op2::Div), Code::AP(Op2::Div), Code::PA(Op2::Div)];
        let bits =
            |r: &[[Block; NB]]| r.iter().flat_map(|b| b.iter().flat_map(|v| v.0.map(f64::to_bits))).collect::<Vec<_>>();
        for code in codes {
            for n in 1..=NB * B {
                // The operands' padding lanes repeat row n - 1, as everywhere.
                let lanes = |v: &[f64]| {
                    let mut r = [Block([0.0; B]); NB];
                    for l in 0..NB * B {
                        *lane(&mut r, l) = v[l.min(n - 1)];
                    }
                    r
                };
                let args = [Args { out: 2, a: 0, b: 1, p: 0, ..Args::default() }];
                let run = |blocks: bool| {
                    let mut values = vec![lanes(&xs), lanes(&ys), [Block([0.0; B]); NB]];
                    let mut parts = vec![[Block([0.0; B]); NB]; 2];
                    let mut regs = Regs { values: &mut values, partials: &mut parts, tangents: &mut [] };
                    if blocks {
                        partial_blocks(code, &args, &mut regs);
                    } else {
                        partials(code, &args, &mut regs, n);
                    }
                    (bits(&values[2..]), bits(&parts))
                };
                assert_eq!(run(true), run(false), "{code:?}, {n} rows");
            }
        }
    }
}
