//! Exact Jacobians of a tape by forward-mode AD (num-dual).
//!
//! A [`Plan`] is made once per tape and set of free inputs. It splits the
//! free inputs into *seed groups* of at most [`MAX_WIDTH`] and, for each
//! group, keeps only the nodes that depend on it (its cone). Evaluation is a
//! value pass in `f64`, then one pass per group with static-size duals of
//! the group's width, in which nodes outside the cone are read as plain
//! numbers. Inputs that share their cone (the three angles of a rotation
//! chain) share a pass; inputs with small cones (a bias added at the end)
//! cost a few operations each. The grouping minimises a simple cost model:
//! cone size times the work of one dual operation at that width.

use super::eval::{Code, Inst, run};
use super::{Node, Tape};
use crate::ir::Input;
use num_dual::DualSVec64;

/// Widest seed group (largest static dual used).
pub const MAX_WIDTH: usize = 16;
const WIDTHS: [usize; 5] = [1, 2, 4, 8, 16];

fn width_for(n: usize) -> usize {
    WIDTHS.iter().copied().find(|w| *w >= n).unwrap_or(MAX_WIDTH)
}

#[derive(Debug, Clone)]
struct Group {
    width: usize,
    /// (local register, node, Jacobian column) of each seeded input.
    seeds: Vec<(u32, u32, usize)>,
    insts: Vec<Inst>,
    n_regs: usize,
    /// (output row, local register) of outputs in the cone.
    outs: Vec<(usize, u32)>,
}

/// How to evaluate one tape's Jacobian with respect to chosen inputs.
#[derive(Debug, Clone)]
pub struct Plan {
    n_nodes: usize,
    consts: Vec<(u32, f64)>,
    /// (node, position in the tape's input list)
    inputs: Vec<(u32, u32)>,
    value: Vec<Inst>,
    outputs: Vec<u32>,
    n_free: usize,
    groups: Vec<Group>,
}

/// Scratch buffers for [`Plan::eval`]; reuse one per thread.
#[derive(Debug, Default)]
pub struct Workspace {
    values: Vec<f64>,
    d1: Vec<DualSVec64<1>>,
    d2: Vec<DualSVec64<2>>,
    d4: Vec<DualSVec64<4>>,
    d8: Vec<DualSVec64<8>>,
    d16: Vec<DualSVec64<16>>,
}

impl Plan {
    /// Plans the Jacobian of `tape`'s outputs with respect to `free`
    /// (columns in that order). Free inputs the tape does not read get zero
    /// columns.
    pub fn new(tape: &Tape, free: &[Input]) -> Plan {
        let n = tape.nodes.len();
        let mut consts = Vec::new();
        let mut inputs = Vec::new();
        let mut value = Vec::new();
        for (k, node) in tape.nodes.iter().enumerate() {
            let k = k as u32;
            match *node {
                Node::Const(c) => consts.push((k, c)),
                Node::Input(i) => inputs.push((k, i)),
                Node::Op1(op, a) => value.push(Inst { code: Code::U(op), out: k, a, b: 0 }),
                Node::Op2(op, a, b) => value.push(Inst { code: Code::AA(op), out: k, a, b }),
            }
        }
        // Seed node and column of every free input the tape reads.
        let mut seed_nodes: Vec<(u32, usize)> = Vec::new();
        for (col, f) in free.iter().enumerate() {
            if let Some(pos) = tape.input_index(*f)
                && let Some((node, _)) = inputs.iter().find(|(_, i)| *i as usize == pos)
            {
                seed_nodes.push((*node, col));
            }
        }
        let p = seed_nodes.len();
        let words = p.div_ceil(64).max(1);
        // deps[node]: which seeds the node depends on (bitset).
        let mut deps = vec![0u64; n * words];
        for (s, (node, _)) in seed_nodes.iter().enumerate() {
            deps[*node as usize * words + s / 64] |= 1 << (s % 64);
        }
        for (k, node) in tape.nodes.iter().enumerate() {
            let (a, b) = match *node {
                Node::Op1(_, a) => (a as usize, usize::MAX),
                Node::Op2(_, a, b) => (a as usize, b as usize),
                _ => continue,
            };
            for w in 0..words {
                let mut v = deps[a * words + w];
                if b != usize::MAX {
                    v |= deps[b * words + w];
                }
                deps[k * words + w] |= v;
            }
        }
        let groups = group_seeds(&deps, words, n, p)
            .into_iter()
            .map(|members| build_group(tape, &members, &seed_nodes, &deps, words))
            .collect();
        Plan { n_nodes: n, consts, inputs, value, outputs: tape.outputs.clone(), n_free: free.len(), groups }
    }

    pub fn n_outputs(&self) -> usize {
        self.outputs.len()
    }

    pub fn n_free(&self) -> usize {
        self.n_free
    }

    /// Number of derivative passes and their widths (for diagnostics and
    /// benchmarks).
    pub fn pass_widths(&self) -> Vec<usize> {
        self.groups.iter().map(|g| g.width).collect()
    }

    /// Evaluates outputs and Jacobian. `inputs` follows the tape's input
    /// list; `jac` is row-major, outputs by free inputs.
    pub fn eval(&self, ws: &mut Workspace, inputs: &[f64], out: &mut [f64], jac: &mut [f64]) {
        ws.values.resize(self.n_nodes, 0.0);
        let values = &mut ws.values;
        for (k, c) in &self.consts {
            values[*k as usize] = *c;
        }
        for (k, i) in &self.inputs {
            values[*k as usize] = inputs[*i as usize];
        }
        run::<f64>(&self.value, values, &[]);
        for (o, r) in out.iter_mut().zip(&self.outputs) {
            *o = values[*r as usize];
        }
        jac.iter_mut().for_each(|x| *x = 0.0);
        let values = &ws.values;
        for g in &self.groups {
            match g.width {
                1 => pass::<1>(g, &mut ws.d1, values, jac, self.n_free),
                2 => pass::<2>(g, &mut ws.d2, values, jac, self.n_free),
                4 => pass::<4>(g, &mut ws.d4, values, jac, self.n_free),
                8 => pass::<8>(g, &mut ws.d8, values, jac, self.n_free),
                _ => pass::<16>(g, &mut ws.d16, values, jac, self.n_free),
            }
        }
    }
}

fn pass<const W: usize>(g: &Group, buf: &mut Vec<DualSVec64<W>>, values: &[f64], jac: &mut [f64], ncols: usize) {
    if buf.len() < g.n_regs {
        buf.resize(g.n_regs, DualSVec64::from_re(0.0));
    }
    for (k, (reg, node, _)) in g.seeds.iter().enumerate() {
        buf[*reg as usize] = DualSVec64::from_re(values[*node as usize]).derivative(k);
    }
    run(&g.insts, buf, values);
    for (row, reg) in &g.outs {
        if let Some(eps) = &buf[*reg as usize].eps.0 {
            for (k, (_, _, col)) in g.seeds.iter().enumerate() {
                jac[row * ncols + col] = eps[k];
            }
        }
    }
}

fn cone_size(deps: &[u64], words: usize, n: usize, mask: &[u64]) -> usize {
    (0..n).filter(|k| (0..words).any(|w| deps[k * words + w] & mask[w] != 0)).count()
}

fn cost(cone: usize, members: usize) -> f64 {
    // One dual operation costs about one value plus two per derivative lane.
    cone as f64 * (1.0 + 2.0 * width_for(members) as f64)
}

/// Agglomerative grouping: start from singletons, merge the pair with the
/// largest saving while any merge saves work.
fn group_seeds(deps: &[u64], words: usize, n: usize, p: usize) -> Vec<Vec<usize>> {
    let mask_of = |members: &[usize]| {
        let mut m = vec![0u64; words];
        for s in members {
            m[s / 64] |= 1 << (s % 64);
        }
        m
    };
    let mut groups: Vec<(Vec<usize>, usize)> =
        (0..p).map(|s| (vec![s], cone_size(deps, words, n, &mask_of(&[s])))).collect();
    // Large problems: merging is quadratic; beyond this, chunk in order.
    if p > 256 {
        return (0..p).collect::<Vec<_>>().chunks(MAX_WIDTH).map(|c| c.to_vec()).collect();
    }
    loop {
        let mut best: Option<(f64, usize, usize, usize)> = None;
        for i in 0..groups.len() {
            for j in i + 1..groups.len() {
                let size = groups[i].0.len() + groups[j].0.len();
                if size > MAX_WIDTH {
                    continue;
                }
                let mut members = groups[i].0.clone();
                members.extend_from_slice(&groups[j].0);
                let cone = cone_size(deps, words, n, &mask_of(&members));
                let saving =
                    cost(groups[i].1, groups[i].0.len()) + cost(groups[j].1, groups[j].0.len()) - cost(cone, size);
                if saving > 0.0 && best.is_none_or(|b| saving > b.0) {
                    best = Some((saving, i, j, cone));
                }
            }
        }
        let Some((_, i, j, cone)) = best else { break };
        let gj = groups.remove(j);
        groups[i].0.extend(gj.0);
        groups[i].1 = cone;
    }
    groups.into_iter().map(|g| g.0).collect()
}

fn build_group(tape: &Tape, members: &[usize], seed_nodes: &[(u32, usize)], deps: &[u64], words: usize) -> Group {
    let mut mask = vec![0u64; words];
    for s in members {
        mask[s / 64] |= 1 << (s % 64);
    }
    let active = |k: usize| (0..words).any(|w| deps[k * words + w] & mask[w] != 0);
    let mut local = vec![u32::MAX; tape.nodes.len()];
    let mut n_regs = 0u32;
    let mut seeds = Vec::new();
    let mut insts = Vec::new();
    for (k, node) in tape.nodes.iter().enumerate() {
        if !active(k) {
            continue;
        }
        local[k] = n_regs;
        n_regs += 1;
        match *node {
            Node::Input(_) => {
                if let Some(m) = members.iter().position(|s| seed_nodes[*s].0 as usize == k) {
                    let _ = m;
                    let col = seed_nodes.iter().find(|(nd, _)| *nd as usize == k).map(|x| x.1).unwrap_or(0);
                    seeds.push((local[k], k as u32, col));
                }
            }
            Node::Op1(op, a) => insts.push(Inst { code: Code::U(op), out: local[k], a: local[a as usize], b: 0 }),
            Node::Op2(op, a, b) => {
                let (aa, ab) = (active(a as usize), active(b as usize));
                let code = match (aa, ab) {
                    (true, true) => Code::AA(op),
                    (true, false) => Code::AP(op),
                    _ => Code::PA(op),
                };
                let ra = if aa { local[a as usize] } else { a };
                let rb = if ab { local[b as usize] } else { b };
                insts.push(Inst { code, out: local[k], a: ra, b: rb });
            }
            Node::Const(_) => {}
        }
    }
    // Seeds in member order, so derivative index k is the k-th member.
    seeds.sort_by_key(|(_, node, _)| members.iter().position(|s| seed_nodes[*s].0 == *node).unwrap_or(usize::MAX));
    let outs = tape
        .outputs
        .iter()
        .enumerate()
        .filter(|(_, r)| active(**r as usize))
        .map(|(row, r)| (row, local[*r as usize]))
        .collect();
    Group { width: width_for(members.len()), seeds, insts, n_regs: n_regs as usize, outs }
}
