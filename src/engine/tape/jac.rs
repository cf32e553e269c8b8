//! Exact Jacobians of a tape by forward-mode AD with num-dual.
//!
//! A [`Plan`] is made once per tape and set of free inputs. It evaluates
//! outputs and Jacobian for one row ([`Plan::eval`]) or, much faster per
//! row, for many at once ([`Plan::eval_batch`]). Every derivative comes from
//! num-dual through the generic evaluator in [`super::eval`]; this module
//! only decides what to evaluate and applies the chain rule.
//!
//! * **Value pass.** Every node's value, in `f64`. A node whose derivative
//!   costs real work (sine, square root, division...) also gets its local
//!   partial derivatives with respect to its operands, from the same
//!   evaluator on [`Dual64`](num_dual::Dual64) operands seeded with 1, so
//!   that each transcendental function is evaluated once per row however
//!   many columns follow. A sine and a cosine of the same operand are fused
//!   into one `sin_cos`.
//! * **Tangent passes.** One forward pass per free input pushes a plain
//!   `f64` tangent through the nodes that depend on it (its cone), reading
//!   everything else as plain values. A node with stored partials applies
//!   the chain rule (sum of partial times operand tangent). A polynomial
//!   node (`+`, `-`, `*`, negation) is instead re-evaluated on (value,
//!   tangent) duals, which costs no more than the chain rule and needs no
//!   stored partials. A node that only adds a passive value to its active
//!   operand (or subtracts one from it) has that operand's tangent, bit for
//!   bit: it shares the register and costs nothing (in the reference model
//!   this removes 43 % of the coarse stage's tangent instructions and 22 %
//!   of the fine stage's). Passes are not merged into wider ones: with rows in
//!   vector lanes (below) a merged pass saves nothing, it only adds the
//!   union of the cones.
//! * **Shared inputs.** A caller may say which inputs are the same in
//!   every row of one call ([`Plan::new_shared`]: parameters and upstream
//!   estimates, in a stage's residuals). A node that reads only those and
//!   constants, and that no free input reaches, has the same value in every
//!   row: it is computed once per call, in one block (the *prelude*), and
//!   only the values rows read are copied into their lanes. The results are
//!   those of every lane computing it, bit for bit (the same operations). In
//!   the reference's time-series stages this is 40 % of the operations
//!   (the compensation by held device-level estimates) and most inputs.
//! * **Execution.** Both passes are compiled to programs in which nodes
//!   of equal depth that use the same kernel form one batch, executed over
//!   all rows at once (module `lanes`): interpretation costs once per
//!   batch and node, not per node and row. On x86-64 CPUs with AVX2 the
//!   evaluation is compiled a second time for AVX2, which computes the same
//!   IEEE operations on wider vectors (identical results).

use super::eval::Code;
use super::lanes::{Args, B, Block, Kernel, MAX_BLOCKS, Program, Regs};
use super::{Node, Tape};
use crate::lang::ir::{Input, Op1, Op2};

/// Most rows evaluated together; larger batches are split evenly.
const MAX_ROWS: usize = MAX_BLOCKS * B;

/// The tangent register that holds 1 in every lane: the tangent of a pass's
/// free input.
const ONE: u32 = 0;

/// How to evaluate one tape's Jacobian with respect to chosen inputs.
#[derive(Debug, Clone)]
pub struct Plan {
    /// Value registers: the tape's inputs in order, then its constants,
    /// then its operations.
    n_values: usize,
    n_inputs: usize,
    consts: Vec<(u32, f64)>,
    outputs: Vec<u32>,
    n_free: usize,
    n_partials: usize,
    n_tangents: usize,
    /// The operations on shared inputs and constants alone, run once per
    /// call in one block.
    prelude: Program,
    /// Value registers computed by the prelude (or shared inputs and
    /// constants) that the row programs or the outputs read: copied into
    /// every row's lanes.
    frontier: Vec<u32>,
    /// Positions in the tape's input list of the inputs supplied once per
    /// call, and of those supplied per row.
    shared_inputs: Vec<u32>,
    row_inputs: Vec<u32>,
    values: Program,
    tangents: Program,
    /// (tangent register, position in a row's Jacobian) of every entry that
    /// depends on a free input; the others are 0.
    entries: Vec<(u32, u32)>,
    n_passes: usize,
}

/// Scratch registers for [`Plan::eval`] and [`Plan::eval_batch`]; reuse one
/// per thread. They grow to the largest plan and batch seen and are never
/// shrunk, so evaluation does not allocate once warm.
#[derive(Debug, Default)]
pub struct Workspace {
    /// The prelude's registers, one block each.
    shared: Vec<Block>,
    /// [`Plan::eval_batch`]'s inputs split into shared and per-row ones.
    split: (Vec<f64>, Vec<f64>),
    values: Vec<Block>,
    partials: Vec<Block>,
    tangents: Vec<Block>,
}

/// Whether tangents go through this operation by re-evaluating it on duals
/// rather than by stored partials (see the module documentation).
fn reevaluated(node: &Node) -> bool {
    matches!(node, Node::Op1(Op1::Neg, _) | Node::Op2(Op2::Add | Op2::Sub | Op2::Mul, ..))
}

impl Plan {
    /// Plans the Jacobian of `tape`'s outputs with respect to `free`
    /// (columns in that order). Free inputs the tape does not read get zero
    /// columns.
    pub fn new(tape: &Tape, free: &[Input]) -> Plan {
        Plan::new_shared(tape, free, &|_| false)
    }

    /// [`Plan::new`] for calls in which every row has the same value of each
    /// input for which `shared` holds. Such an input is supplied once per
    /// call ([`Plan::eval_rows`]); the nodes that read only those and
    /// constants, and no free input, are computed once per call.
    pub fn new_shared(tape: &Tape, free: &[Input], shared: &dyn Fn(Input) -> bool) -> Plan {
        let vreg = value_registers(tape);
        let consts = tape
            .nodes
            .iter()
            .enumerate()
            .filter_map(|(k, node)| match node {
                Node::Const(c) => Some((vreg[k], *c)),
                _ => None,
            })
            .collect();
        // Node and column of every free input the tape reads.
        let seeds: Vec<(usize, usize)> = free
            .iter()
            .enumerate()
            .filter_map(|(col, f)| {
                let pos = tape.input_index(*f)? as u32;
                let node = tape.nodes.iter().position(|n| *n == Node::Input(pos))?;
                Some((node, col))
            })
            .collect();
        let cones: Vec<Vec<bool>> = seeds.iter().map(|(node, _)| cone(tape, *node)).collect();
        let active: Vec<bool> = (0..tape.nodes.len()).map(|k| cones.iter().any(|c| c[k])).collect();
        let depth = depths(tape);
        let is_shared: Vec<bool> = tape.inputs.iter().map(|i| shared(*i)).collect();
        let uniform = uniform_nodes(tape, &is_shared);
        let hoisted: Vec<bool> =
            (0..tape.nodes.len()).map(|k| uniform[k] && !active[k] && operation(&tape.nodes[k]).is_some()).collect();
        let values = value_pass(tape, &vreg, &active, &hoisted, &depth);
        let mut t = TangentPasses::new(Layout { tape, vreg: &vreg, slots: &values.slots, depth: &depth });
        for ((node, col), cone) in seeds.iter().zip(&cones) {
            t.add(*node, (*col, free.len()), cone);
        }
        let outputs: Vec<u32> = tape.outputs.iter().map(|r| vreg[*r as usize]).collect();
        let mut uniform_reg = vec![false; tape.nodes.len()];
        for (k, u) in uniform.iter().enumerate() {
            uniform_reg[vreg[k] as usize] = *u;
        }
        let mut frontier: Vec<u32> = values
            .insts
            .iter()
            .chain(&t.insts)
            .flat_map(|(_, kernel, a)| value_reads(*kernel, a))
            .chain(outputs.iter().copied())
            .filter(|r| uniform_reg[*r as usize])
            .collect();
        frontier.sort_unstable();
        frontier.dedup();
        let (shared_inputs, row_inputs) = (0..tape.inputs.len() as u32).partition(|i| is_shared[*i as usize]);
        Plan {
            n_values: tape.nodes.len(),
            n_inputs: tape.inputs.len(),
            consts,
            prelude: Program::new(&values.prelude),
            frontier,
            shared_inputs,
            row_inputs,
            outputs,
            n_free: free.len(),
            n_partials: values.n_partials,
            n_tangents: t.n_regs as usize,
            values: Program::new(&values.insts),
            tangents: Program::new(&t.insts),
            entries: t.entries,
            n_passes: seeds.len(),
        }
    }

    pub fn n_outputs(&self) -> usize {
        self.outputs.len()
    }

    pub fn n_free(&self) -> usize {
        self.n_free
    }

    /// Which entries of a row's Jacobian (outputs by free inputs, row-major)
    /// can be nonzero: those that depend on their free input. The others
    /// are zero in every row.
    pub fn structure(&self) -> Vec<bool> {
        let mut s = vec![false; self.outputs.len() * self.n_free];
        for (_, at) in &self.entries {
            s[*at as usize] = true;
        }
        s
    }

    /// Number of values one row supplies: the length of the tape's input
    /// list.
    pub fn n_inputs(&self) -> usize {
        self.n_inputs
    }

    /// The width of each tangent pass: one per free input the tape reads.
    pub fn pass_widths(&self) -> Vec<usize> {
        vec![1; self.n_passes]
    }

    /// Number of batches (dispatches) of the value and tangent programs.
    pub fn n_batches(&self) -> (usize, usize) {
        (self.values.n_batches(), self.tangents.n_batches())
    }

    /// Evaluates outputs and Jacobian of one row. `inputs` follows the
    /// tape's input list; `out` has [`Plan::n_outputs`] entries; `jac` is
    /// row-major, outputs by free inputs.
    pub fn eval(&self, ws: &mut Workspace, inputs: &[f64], out: &mut [f64], jac: &mut [f64]) {
        self.eval_batch(ws, &inputs[..self.n_inputs], 1, out, jac);
    }

    /// Evaluates outputs and Jacobians of `rows` rows at once, several times
    /// faster per row than [`Plan::eval`]. Row `r`'s inputs are
    /// `inputs[r * n_inputs..(r + 1) * n_inputs]` (in the tape's input
    /// order), its outputs `out[r * n_outputs..(r + 1) * n_outputs]` and its
    /// Jacobian (row-major, outputs by free inputs) the `n_outputs * n_free`
    /// entries of `jac` from `r * n_outputs * n_free`: stacked, `jac` is the
    /// `(rows * n_outputs) x n_free` Jacobian of all rows. Results equal
    /// those of [`Plan::eval`] row by row, bit for bit.
    /// A plan with shared inputs ([`Plan::new_shared`]) reads them from the
    /// first row.
    pub fn eval_batch(&self, ws: &mut Workspace, inputs: &[f64], rows: usize, out: &mut [f64], jac: &mut [f64]) {
        let ni = self.n_inputs;
        assert_eq!(inputs.len(), rows * ni, "inputs: rows x n_inputs");
        if self.shared_inputs.is_empty() || rows == 0 {
            return self.eval_rows(ws, &[], inputs, rows, out, jac);
        }
        let (mut shared, mut per_row) = std::mem::take(&mut ws.split);
        shared.clear();
        shared.extend(self.shared_inputs.iter().map(|i| inputs[*i as usize]));
        per_row.clear();
        for row in inputs.chunks_exact(ni) {
            per_row.extend(self.row_inputs.iter().map(|i| row[*i as usize]));
        }
        self.eval_rows(ws, &shared, &per_row, rows, out, jac);
        ws.split = (shared, per_row);
    }

    /// Number of inputs supplied once per call, and per row
    /// ([`Plan::eval_rows`]).
    pub fn n_shared_inputs(&self) -> (usize, usize) {
        (self.shared_inputs.len(), self.row_inputs.len())
    }

    /// [`Plan::eval_batch`] with the shared inputs given once: `shared`
    /// holds them and `inputs` each row's others, both in the order of the
    /// tape's input list.
    pub fn eval_rows(
        &self,
        ws: &mut Workspace,
        shared: &[f64],
        inputs: &[f64],
        rows: usize,
        out: &mut [f64],
        jac: &mut [f64],
    ) {
        let (ni, no, nj) = (self.row_inputs.len(), self.outputs.len(), self.outputs.len() * self.n_free);
        assert_eq!(shared.len(), self.shared_inputs.len(), "shared: one value per shared input");
        assert_eq!(inputs.len(), rows * ni, "inputs: rows x per-row inputs");
        assert_eq!(out.len(), rows * no, "out: rows x n_outputs");
        assert_eq!(jac.len(), rows * nj, "jac: rows x n_outputs x n_free");
        if rows == 0 {
            return;
        }
        self.prelude(ws, shared);
        let per = rows.div_ceil(rows.div_ceil(MAX_ROWS));
        // The chunks of one call share the prelude's values: the first
        // chunk of each width broadcasts them into its lanes, the later
        // ones of that width find them there (no chunk writes them).
        let mut filled = 0;
        for r in (0..rows).step_by(per) {
            let n = per.min(rows - r);
            let (i, o, j) =
                (&inputs[r * ni..(r + n) * ni], &mut out[r * no..(r + n) * no], &mut jac[r * nj..(r + n) * nj]);
            let nb = n.div_ceil(B).min(MAX_BLOCKS);
            let fill = filled != nb;
            filled = nb;
            match nb {
                1 => self.chunk::<1>(ws, i, n, o, j, fill),
                2 => self.chunk::<2>(ws, i, n, o, j, fill),
                3 => self.chunk::<3>(ws, i, n, o, j, fill),
                4 => self.chunk::<4>(ws, i, n, o, j, fill),
                5 => self.chunk::<5>(ws, i, n, o, j, fill),
                6 => self.chunk::<6>(ws, i, n, o, j, fill),
                7 => self.chunk::<7>(ws, i, n, o, j, fill),
                _ => self.chunk::<MAX_BLOCKS>(ws, i, n, o, j, fill),
            }
        }
    }

    /// Runs the prelude in one block: the shared inputs and constants, and
    /// the operations on them alone.
    fn prelude(&self, ws: &mut Workspace, shared: &[f64]) {
        let file = grow::<1>(&mut ws.shared, self.n_values);
        for (i, v) in self.shared_inputs.iter().zip(shared) {
            file[*i as usize] = [Block([*v; B])];
        }
        for (r, c) in &self.consts {
            file[*r as usize] = [Block([*c; B])];
        }
        let mut regs = Regs { values: file, partials: &mut [], tangents: &mut [] };
        self.prelude.run(&mut regs, 1);
    }

    /// Evaluates `n` rows in registers of `NB` blocks, compiled for AVX2 if
    /// the CPU has it. With `fill`, the prelude's values the rows read are
    /// broadcast into the lanes first; without, the last chunk of this
    /// width, after the same prelude, left them there.
    fn chunk<const NB: usize>(
        &self,
        ws: &mut Workspace,
        inputs: &[f64],
        n: usize,
        out: &mut [f64],
        jac: &mut [f64],
        fill: bool,
    ) {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, as just checked.
            return unsafe { self.chunk_avx2::<NB>(ws, inputs, n, out, jac, fill) };
        }
        self.chunk_in::<NB>(ws, inputs, n, out, jac, fill)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn chunk_avx2<const NB: usize>(
        &self,
        ws: &mut Workspace,
        inputs: &[f64],
        n: usize,
        out: &mut [f64],
        jac: &mut [f64],
        fill: bool,
    ) {
        self.chunk_in::<NB>(ws, inputs, n, out, jac, fill)
    }

    #[inline(always)]
    fn chunk_in<const NB: usize>(
        &self,
        ws: &mut Workspace,
        inputs: &[f64],
        n: usize,
        out: &mut [f64],
        jac: &mut [f64],
        fill: bool,
    ) {
        let mut regs = Regs {
            values: grow::<NB>(&mut ws.values, self.n_values),
            partials: grow::<NB>(&mut ws.partials, self.n_partials),
            tangents: grow::<NB>(&mut ws.tangents, self.n_tangents),
        };
        load_rows(regs.values, &self.row_inputs, inputs, n);
        if fill {
            for r in &self.frontier {
                regs.values[*r as usize] = [ws.shared[*r as usize]; NB];
            }
        }
        self.values.run(&mut regs, n);
        let no = self.outputs.len();
        for (j, r) in self.outputs.iter().enumerate() {
            scatter(&regs.values[*r as usize], &mut out[j..], no, n);
        }
        regs.tangents[ONE as usize] = [Block([1.0; B]); NB];
        self.tangents.run(&mut regs, n);
        jac.fill(0.0);
        for (t, at) in &self.entries {
            scatter(&regs.tangents[*t as usize], &mut jac[*at as usize..], no * self.n_free, n);
        }
    }
}

/// Loads the `n` rows of `inputs` (row-major, one value per entry of `at`)
/// into the lanes of registers `at`; padding lanes repeat the last row.
#[inline(always)]
fn load_rows<const NB: usize>(regs: &mut [[Block; NB]], at: &[u32], inputs: &[f64], n: usize) {
    let ni = at.len();
    for k in 0..NB {
        let rows: [&[f64]; B] = std::array::from_fn(|l| &inputs[(k * B + l).min(n - 1) * ni..][..ni]);
        for (i, r) in at.iter().enumerate() {
            let mut block = [0.0; B];
            for (x, row) in block.iter_mut().zip(rows) {
                *x = row[i];
            }
            regs[*r as usize][k] = Block(block);
        }
    }
}

/// The nodes whose value is the same in every row of a call: constants,
/// shared inputs, and operations on those alone.
fn uniform_nodes(tape: &Tape, shared: &[bool]) -> Vec<bool> {
    let mut u = vec![false; tape.nodes.len()];
    for (k, node) in tape.nodes.iter().enumerate() {
        u[k] = match *node {
            Node::Const(_) => true,
            Node::Input(i) => shared[i as usize],
            Node::Op1(_, a) => u[a as usize],
            Node::Op2(_, a, b) => u[a as usize] && u[b as usize],
        };
    }
    u
}

/// The value registers an instruction reads.
fn value_reads(kernel: Kernel, a: &Args) -> impl Iterator<Item = u32> {
    let regs = match kernel {
        Kernel::Value(_) | Kernel::Partials(_) | Kernel::Dual(_) => [Some(a.a), Some(a.b)],
        Kernel::SinCos | Kernel::SinCosPartials => [Some(a.a), None],
        Kernel::Scale | Kernel::Sum => [None, None],
    };
    regs.into_iter().flatten()
}

/// `dst[l * stride] = src[l]` for the first `n` lanes of `src`.
#[inline(always)]
fn scatter<const NB: usize>(src: &[Block; NB], dst: &mut [f64], stride: usize, n: usize) {
    for (k, block) in src[..n / B].iter().enumerate() {
        let dst = &mut dst[k * B * stride..][..(B - 1) * stride + 1];
        for (l, x) in block.iter().enumerate() {
            dst[l * stride] = *x;
        }
    }
    for l in n / B * B..n {
        dst[l * stride] = src[l / B][l % B];
    }
}

/// `n` registers of `NB` blocks at the start of `buf`, which grows as
/// needed.
#[inline(always)]
fn grow<const NB: usize>(buf: &mut Vec<Block>, n: usize) -> &mut [[Block; NB]] {
    if buf.len() < n * NB {
        buf.resize(n * NB, Block([0.0; B]));
    }
    buf[..n * NB].as_chunks_mut::<NB>().0
}

/// The value register of every node: inputs first, in the order of the
/// tape's input list, then constants, then operations in tape order (so an
/// operation's register is above its operands').
fn value_registers(tape: &Tape) -> Vec<u32> {
    let ni = tape.inputs.len() as u32;
    let mut next = ni;
    let mut vreg = vec![0; tape.nodes.len()];
    for rank in 0..2 {
        for (k, node) in tape.nodes.iter().enumerate() {
            match (rank, node) {
                (0, Node::Input(i)) => vreg[k] = *i,
                (0, Node::Const(_)) | (1, Node::Op1(..) | Node::Op2(..)) => {
                    vreg[k] = next;
                    next += 1;
                }
                _ => {}
            }
        }
    }
    vreg
}

/// Depth of every node: 0 for constants and inputs, else one more than its
/// deepest operand. Nodes of equal depth are independent.
fn depths(tape: &Tape) -> Vec<u32> {
    let mut d = vec![0u32; tape.nodes.len()];
    for (k, node) in tape.nodes.iter().enumerate() {
        d[k] = match *node {
            Node::Op1(_, a) => d[a as usize] + 1,
            Node::Op2(_, a, b) => d[a as usize].max(d[b as usize]) + 1,
            _ => 0,
        };
    }
    d
}

/// The nodes that depend on node `seed` (including it).
fn cone(tape: &Tape, seed: usize) -> Vec<bool> {
    let mut c = vec![false; tape.nodes.len()];
    c[seed] = true;
    for (k, node) in tape.nodes.iter().enumerate().skip(seed + 1) {
        c[k] = match *node {
            Node::Op1(_, a) => c[a as usize],
            Node::Op2(_, a, b) => c[a as usize] || c[b as usize],
            _ => false,
        };
    }
    c
}

/// Whether an operation passes its active operand's tangent through
/// unchanged: a passive value added to it or subtracted from it.
fn forwards(code: Code) -> bool {
    matches!(code, Code::AP(Op2::Add | Op2::Sub) | Code::PA(Op2::Add))
}

/// An operation node's code (with both operands active) and operands.
fn operation(node: &Node) -> Option<(Code, u32, u32)> {
    match *node {
        Node::Op1(op, a) => Some((Code::U(op), a, a)),
        Node::Op2(op, a, b) => Some((Code::AA(op), a, b)),
        _ => None,
    }
}

/// The instructions of the value pass, tagged with depth, and where they
/// store partials.
struct ValuePass {
    insts: Vec<(u32, Kernel, Args)>,
    /// The instructions of the hoisted nodes, for the prelude.
    prelude: Vec<(u32, Kernel, Args)>,
    /// The partial slot of every node that stores partials: d / d a, then
    /// d / d b for a binary operation.
    slots: Vec<Option<u32>>,
    n_partials: usize,
}

/// Plans the value pass over nodes of which `active` ones depend on a free
/// input and `hoisted` ones go to the prelude.
fn value_pass(tape: &Tape, vreg: &[u32], active: &[bool], hoisted: &[bool], depth: &[u32]) -> ValuePass {
    let n = tape.nodes.len();
    // Sine and cosine nodes of each operand (each is unique: the tape shares
    // common subexpressions).
    let (mut sin_of, mut cos_of) = (vec![None; n], vec![None; n]);
    for (k, node) in tape.nodes.iter().enumerate() {
        match *node {
            Node::Op1(Op1::Sin, a) => sin_of[a as usize] = Some(k),
            Node::Op1(Op1::Cos, a) => cos_of[a as usize] = Some(k),
            _ => {}
        }
    }
    let mut slots = vec![None; n];
    let mut n_slots = 0u32;
    let (mut insts, mut prelude) = (Vec::new(), Vec::new());
    for (k, node) in tape.nodes.iter().enumerate() {
        let Some((code, a, b)) = operation(node) else { continue };
        let insts = if hoisted[k] { &mut prelude } else { &mut insts };
        let args = Args { out: vreg[k], a: vreg[a as usize], b: vreg[b as usize], p: n_slots, ..Args::default() };
        if let (Node::Op1(Op1::Sin | Op1::Cos, _), Some(sin), Some(cos)) =
            (node, sin_of[a as usize], cos_of[a as usize])
        {
            // The pair is emitted once, at the sine.
            if k == sin {
                let kernel = if active[k] { Kernel::SinCosPartials } else { Kernel::SinCos };
                insts.push((depth[k], kernel, Args { b: vreg[cos], ..args }));
                if active[k] {
                    (slots[sin], slots[cos]) = (Some(n_slots), Some(n_slots + 1));
                    n_slots += 2;
                }
            }
        } else if active[k] && !reevaluated(node) {
            slots[k] = Some(n_slots);
            n_slots += if matches!(code, Code::U(_)) { 1 } else { 2 };
            insts.push((depth[k], Kernel::Partials(code), args));
        } else {
            insts.push((depth[k], Kernel::Value(code), args));
        }
    }
    ValuePass { insts, prelude, slots, n_partials: n_slots as usize }
}

/// Where the tangent passes find a tape's nodes: value registers, partial
/// slots and depths.
struct Layout<'t> {
    tape: &'t Tape,
    vreg: &'t [u32],
    slots: &'t [Option<u32>],
    depth: &'t [u32],
}

/// The tangent passes, sharing one register file (above [`ONE`]).
struct TangentPasses<'t> {
    at: Layout<'t>,
    insts: Vec<(u32, Kernel, Args)>,
    n_regs: u32,
    entries: Vec<(u32, u32)>,
}

impl<'t> TangentPasses<'t> {
    fn new(at: Layout<'t>) -> Self {
        TangentPasses { at, insts: Vec::new(), n_regs: ONE + 1, entries: Vec::new() }
    }

    /// Adds the pass of the free input at node `seed`, Jacobian column
    /// `col.0` of `col.1`, over its `cone`.
    fn add(&mut self, seed: usize, col: (usize, usize), cone: &[bool]) {
        let Layout { tape, vreg, slots, depth } = self.at;
        let mut treg = vec![u32::MAX; tape.nodes.len()];
        treg[seed] = ONE;
        for (k, node) in tape.nodes.iter().enumerate().skip(seed + 1) {
            let Some((code, a, b)) = operation(node).filter(|_| cone[k]) else { continue };
            let (ca, cb) = (cone[a as usize], cone[b as usize]);
            let code = match (code, ca, cb) {
                (Code::AA(op), true, false) => Code::AP(op),
                (Code::AA(op), false, true) => Code::PA(op),
                _ => code,
            };
            // A passive operand's tangent register stands in for the other
            // (it is not read).
            let (ta, tb) = (treg[if ca { a } else { b } as usize], treg[if cb { b } else { a } as usize]);
            if forwards(code) {
                // Adding a passive value to a dual, or subtracting one from
                // it, keeps its `eps` as it is: share the register.
                treg[k] = ta;
                continue;
            }
            treg[k] = self.n_regs;
            self.n_regs += 1;
            let args = Args { out: treg[k], a: vreg[a as usize], b: vreg[b as usize], ta, tb, p: 0 };
            let (kernel, args) = if reevaluated(node) {
                (Kernel::Dual(code), args)
            } else {
                let p = slots[k].expect("an active node that is not re-evaluated stores partials");
                match code {
                    Code::AA(_) => (Kernel::Sum, Args { p, ..args }),
                    Code::PA(_) => (Kernel::Scale, Args { p: p + 1, ..args }),
                    _ => (Kernel::Scale, Args { p, ..args }),
                }
            };
            self.insts.push((depth[k], kernel, args));
        }
        for (row, r) in tape.outputs.iter().enumerate() {
            if cone[*r as usize] {
                self.entries.push((treg[*r as usize], (row * col.1 + col.0) as u32));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::eval::{Code, step};
    use super::*;
    use num_dual::Dual64;

    /// A tape using every kind of kernel: fused and lone sines, stored
    /// partials (unary and binary, transcendental and piecewise), and the
    /// re-evaluated polynomial operations with either operand passive.
    fn tape() -> Tape {
        use Node::{Const, Input as In, Op1 as U, Op2 as Bin};
        let nodes = vec![
            In(0),                 // 0 x
            In(1),                 // 1 y
            In(2),                 // 2 z (> 0)
            In(3),                 // 3 w (never free)
            Const(0.5),            // 4
            U(Op1::Sin, 0),        // 5
            U(Op1::Cos, 0),        // 6
            Bin(Op2::Mul, 5, 1),   // 7  sin x * y
            Bin(Op2::Div, 7, 2),   // 8  / z
            Bin(Op2::Mul, 2, 2),   // 9  z^2
            Bin(Op2::Add, 9, 4),   // 10 z^2 + 0.5
            U(Op1::Sqrt, 10),      // 11
            U(Op1::Tan, 8),        // 12
            Bin(Op2::Atan2, 1, 6), // 13
            Bin(Op2::Mul, 4, 5),   // 14 sin x / 2
            U(Op1::Asin, 14),      // 15
            U(Op1::Exp, 13),       // 16
            U(Op1::Ln, 11),        // 17
            Bin(Op2::Pow, 11, 1),  // 18
            U(Op1::Powi(3), 12),   // 19
            U(Op1::Powf(1.5), 11), // 20
            Bin(Op2::Min, 8, 3),   // 21
            Bin(Op2::Max, 13, 1),  // 22
            Bin(Op2::Sub, 3, 22),  // 23 passive - active
            U(Op1::Neg, 23),       // 24
            Bin(Op2::Lt, 0, 3),    // 25 (derivative 0)
            Bin(Op2::Mul, 25, 24), // 26
            U(Op1::Abs, 26),       // 27
            U(Op1::Recip, 10),     // 28
            Bin(Op2::Sub, 16, 3),  // 29 active - passive
            U(Op1::Sin, 3),        // 30 passive
            Bin(Op2::Add, 30, 19), // 31
            Bin(Op2::Div, 3, 2),   // 32 passive / active
            Bin(Op2::Mul, 17, 18), // 33
        ];
        let outputs = vec![8, 11, 12, 15, 20, 21, 27, 28, 29, 31, 32, 33, 6, 1, 4, 30];
        let inputs = (0..4).map(Input::Param).collect();
        Tape { nodes, inputs, output_lens: vec![outputs.len()], outputs }
    }

    fn row(r: usize) -> [f64; 4] {
        let r = r as f64;
        [0.3 + 0.11 * r, -0.7 + 0.05 * r, 1.2 + 0.02 * r, 0.9 - 0.03 * r]
    }

    /// The Jacobian column of input `i` by evaluating every node on duals
    /// (independent of the plan: no partials, passes or lanes).
    fn dual_column(tape: &Tape, x: &[f64], i: usize) -> Vec<f64> {
        let mut v: Vec<Dual64> = Vec::new();
        for node in &tape.nodes {
            v.push(match *node {
                Node::Const(c) => Dual64::from_re(c),
                Node::Input(k) => Dual64::new(x[k as usize], if k as usize == i { 1.0 } else { 0.0 }),
                Node::Op1(op, a) => step(Code::U(op), v[a as usize], v[a as usize], 0.0, 0.0),
                Node::Op2(op, a, b) => step(Code::AA(op), v[a as usize], v[b as usize], 0.0, 0.0),
            });
        }
        tape.outputs.iter().map(|r| v[*r as usize].eps).collect()
    }

    #[test]
    fn batches_match_rows_values_and_duals() {
        let tape = tape();
        // Columns: z, x, an input the tape does not read, y, x again.
        let free = [Input::Param(2), Input::Param(0), Input::Param(7), Input::Param(1), Input::Param(0)];
        let plan = Plan::new(&tape, &free);
        let (no, nf) = (plan.n_outputs(), plan.n_free());
        let mut ws = Workspace::default();
        for rows in [1, 2, 3, 4, 5, 18, 33, 70] {
            let inputs: Vec<f64> = (0..rows).flat_map(row).collect();
            let (mut out, mut jac) = (vec![0.0; rows * no], vec![f64::NAN; rows * no * nf]);
            plan.eval_batch(&mut ws, &inputs, rows, &mut out, &mut jac);
            let (mut o1, mut j1, mut check) = (vec![0.0; no], vec![0.0; no * nf], vec![0.0; no]);
            let mut regs = Vec::new();
            for r in 0..rows {
                let x = row(r);
                plan.eval(&mut ws, &x, &mut o1, &mut j1);
                assert_eq!(o1, out[r * no..(r + 1) * no], "{rows} rows: outputs of row {r}");
                assert_eq!(j1, jac[r * no * nf..(r + 1) * no * nf], "{rows} rows: Jacobian of row {r}");
                tape.eval_f64(&x, &mut regs, &mut check);
                assert!(o1.iter().zip(&check).all(|(a, b)| a.to_bits() == b.to_bits()), "values of row {r}");
                for (c, f) in free.iter().enumerate() {
                    let want = match tape.input_index(*f) {
                        Some(i) => dual_column(&tape, &x, i),
                        None => vec![0.0; no],
                    };
                    for (k, w) in want.iter().enumerate() {
                        let got = j1[k * nf + c];
                        assert!(
                            (got - w).abs() <= 1e-13 * (1.0 + w.abs()),
                            "row {r}, output {k}, column {c}: {got} vs {w}"
                        );
                    }
                }
            }
        }
    }

    /// Inputs declared shared change nothing in the results: the tape with
    /// `w` (never free) shared computes its sine, its quotient by it and its
    /// constant outputs once per call, and gives every row what each row
    /// computes on its own, bit for bit; a shared free input (`x`) is
    /// still differentiated row by row.
    #[test]
    fn shared_inputs_give_what_every_row_computes() {
        let tape = tape();
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        for free in [vec![Input::Param(2), Input::Param(0), Input::Param(1)], vec![Input::Param(2)], vec![]] {
            let plain = Plan::new(&tape, &free);
            let shared = Plan::new_shared(&tape, &free, &|i| matches!(i, Input::Param(0) | Input::Param(3)));
            assert_eq!(shared.n_shared_inputs(), (2, 2));
            assert!(shared.prelude.n_batches() > 0, "sin w is computed once");
            let (no, nj) = (plain.n_outputs(), plain.n_outputs() * plain.n_free());
            let mut ws = Workspace::default();
            for rows in [1, 3, 18, 33, 70] {
                // x and w as in row 0 in every row; y and z vary.
                let inputs: Vec<f64> = (0..rows)
                    .flat_map(|r| {
                        let (x0, x) = (row(0), row(r));
                        [x0[0], x[1], x[2], x0[3]]
                    })
                    .collect();
                let (mut out, mut jac) = (vec![0.0; rows * no], vec![0.0; rows * nj]);
                let (mut out1, mut jac1) = (out.clone(), vec![f64::NAN; rows * nj]);
                plain.eval_batch(&mut ws, &inputs, rows, &mut out, &mut jac);
                shared.eval_batch(&mut ws, &inputs, rows, &mut out1, &mut jac1);
                assert_eq!(bits(&out), bits(&out1), "{rows} rows: values");
                assert_eq!(bits(&jac), bits(&jac1), "{rows} rows: Jacobian");
                let per_row: Vec<f64> = inputs.chunks(4).flat_map(|r| [r[1], r[2]]).collect();
                shared.eval_rows(&mut ws, &[row(0)[0], row(0)[3]], &per_row, rows, &mut out1, &mut jac1);
                assert_eq!(bits(&out), bits(&out1), "{rows} rows: values given once");
                assert_eq!(bits(&jac), bits(&jac1), "{rows} rows: Jacobian given once");
            }
        }
    }

    /// What the plan can write, by first principles: `x0 * p` (with `p`
    /// passive) depends on the free `x0` alone, `x1 + x2` on both free
    /// inputs it reads, and no output on the free input no node reads.
    #[test]
    fn the_structure_is_what_the_outputs_read() {
        use Node::{Input as In, Op2 as Bin};
        let nodes = vec![In(0), In(1), In(2), In(3), Bin(Op2::Mul, 0, 3), Bin(Op2::Add, 1, 2)];
        let inputs = vec![Input::Param(0), Input::Param(1), Input::Param(2), Input::Param(3)];
        let tape = Tape { nodes, inputs, outputs: vec![4, 5], output_lens: vec![2] };
        let plan = Plan::new(&tape, &[Input::Param(0), Input::Param(1), Input::Param(2), Input::Param(4)]);
        let want = [[true, false, false, false], [false, true, true, false]].concat();
        assert_eq!(plan.structure(), want);
    }

    /// Adding or subtracting passive values costs the tangent passes
    /// nothing: `(x + 0.5) - w` and `w + x` have tangent 1 with no tangent
    /// instruction, while `w - x` still negates (d/dx = -1, first
    /// principles).
    #[test]
    fn passive_sums_forward_the_tangent() {
        use Node::{Const, Input as In, Op2 as Bin};
        let mut nodes = vec![
            In(0),               // 0 x
            In(1),               // 1 w
            Const(0.5),          // 2
            Bin(Op2::Add, 0, 2), // 3 x + 0.5
            Bin(Op2::Sub, 3, 1), // 4 (x + 0.5) - w
            Bin(Op2::Add, 1, 0), // 5 w + x
        ];
        let inputs = vec![Input::Param(0), Input::Param(1)];
        let run = |tape: &Tape, n: usize| {
            let plan = Plan::new(tape, &[Input::Param(0)]);
            let (mut out, mut jac) = (vec![0.0; n], vec![0.0; n]);
            plan.eval(&mut Workspace::default(), &[2.0, 0.25], &mut out, &mut jac);
            (plan.n_batches().1, out, jac)
        };
        let tape = Tape { nodes: nodes.clone(), inputs: inputs.clone(), outputs: vec![4, 5], output_lens: vec![2] };
        assert_eq!(run(&tape, 2), (0, vec![2.25, 2.25], vec![1.0, 1.0]), "no tangent instruction");
        nodes.push(Bin(Op2::Sub, 1, 0)); // 6 w - x
        let tape = Tape { nodes, inputs, outputs: vec![6], output_lens: vec![1] };
        assert_eq!(run(&tape, 1), (1, vec![-1.75], vec![-1.0]), "one negation");
    }

    /// The AVX2 build computes exactly what the baseline build computes.
    #[test]
    fn vector_extensions_do_not_change_results() {
        let tape = tape();
        let plan = Plan::new(&tape, &[Input::Param(0), Input::Param(1), Input::Param(2)]);
        let (no, nj) = (plan.n_outputs(), plan.n_outputs() * plan.n_free());
        let inputs: Vec<f64> = (0..18).flat_map(row).collect();
        let mut ws = Workspace::default();
        let (mut out, mut jac) = (vec![0.0; 18 * no], vec![0.0; 18 * nj]);
        let (mut out0, mut jac0) = (out.clone(), jac.clone());
        plan.prelude(&mut ws, &[]);
        plan.chunk::<5>(&mut ws, &inputs, 18, &mut out, &mut jac, true);
        plan.chunk_in::<5>(&mut ws, &inputs, 18, &mut out0, &mut jac0, true);
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&out), bits(&out0));
        assert_eq!(bits(&jac), bits(&jac0));
    }
}
