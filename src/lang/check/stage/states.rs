//! State-space stages: `state` declarations, their equations (`d/dt x =
//! f` or `next x = f`) and process noise, checked once the whole stage is
//! read (an equation may name a state declared after it).
//!
//! A state is a stage-local parameter group whose value evolves: names,
//! labels, units, `show` and `prior` (its initial uncertainty) are checked
//! as a parameter's, and expressions read it as they read a parameter.
//! What makes the stage a state-space stage is checked here: a time series
//! to evolve over, one equation per state in one form, each the state's
//! shape and in the state's unit (per second for a rate), process noise in
//! the state's unit per root second (a density) or in the state's unit (a
//! standard deviation per step), and `solve ekf`.

use super::*;
use crate::base::settings::SolverKind;
use crate::lang::check::types::Shape;
use crate::lang::model::{Dynamics, DynamicsKind, NoiseForm, StateDef};

/// What a stage's `state` and equation lines gathered, checked at its end.
#[derive(Default)]
pub(super) struct PendingStates {
    /// Each state: its group, its `noise` expression, its declaration.
    pub(super) states: Vec<(usize, Option<ast::Expr>, Span)>,
    pub(super) equations: Vec<(ast::DynamicsKind, ast::Ident, ast::Expr, Span)>,
}

impl PendingStates {
    pub(super) fn any(&self) -> bool {
        !self.states.is_empty() || !self.equations.is_empty()
    }
}

/// `s^(1/2)`: a density's unit is the state's per root second.
const ROOT_TIME: Dim = Dim([0, 1, 0, 0]);

impl<'a> Checker<'a> {
    /// `state NAME[...] = INIT prior S noise Q`.
    pub(super) fn stage_state(&mut self, dr: &mut Draft, p: &ast::ParamDecl, noise: &Option<ast::Expr>) {
        if self.names.contains_key(&p.name.name) || dr.sc.names.contains_key(&p.name.name) {
            self.local_name(&mut dr.sc, &p.name, Local::Time);
            return;
        }
        if let Some(fixed) = p.fixed {
            let d = Diagnostic::error(Kind::Stage, "a state cannot be `fixed`")
                .at(fixed, "here")
                .with_help("a value that does not evolve is a `param`");
            self.err(d);
        }
        if let Some((_, _, span)) = &p.bounds {
            let d = Diagnostic::error(Kind::Stage, "a state cannot have bounds")
                .at(*span, "here")
                .with_note("the filter's states are Gaussian: nothing holds them inside an interval");
            self.err(d);
        }
        if let Some(g) = self.declare_group(p, Some(dr.index)) {
            self.groups[g].state = true;
            dr.sc.names.insert(p.name.name.clone(), Local::Param(g));
            dr.states.states.push((g, noise.clone(), p.span));
        }
    }

    /// `d/dt NAME = EXPR` or `next NAME = EXPR`: kept for the end.
    pub(super) fn stage_dynamics(
        &mut self,
        dr: &mut Draft,
        kind: ast::DynamicsKind,
        target: &ast::Ident,
        value: &ast::Expr,
        span: Span,
    ) {
        dr.states.equations.push((kind, target.clone(), value.clone(), span));
    }

    /// The whole stage's states: source, solver, equations, noise.
    pub(super) fn settle_states(&mut self, s: &ast::StageDecl, dr: &mut Draft) {
        let uses_ekf = dr.st.solver.kind() == SolverKind::Ekf;
        if !dr.states.any() {
            if let StageSource::Recording { .. } = dr.st.source {
                let d = Diagnostic::error(Kind::Stage, "a stage on a recording's samples filters states, and this stage declares none")
                    .at(s.name.span, "every sample is a step of the filter")
                    .with_help("declare `state x = ...` with `d/dt x = ...`, or cut the recording into intervals (`intervals NAME in RECORDING ...`) and put the stage on them");
                self.err(d);
            }
            if uses_ekf {
                let d = Diagnostic::error(Kind::Stage, "`solve ekf` filters states, and this stage declares none")
                    .at(dr.solve_seen.unwrap_or(s.name.span), "ekf")
                    .with_help(
                        "declare `state x = ...` with `d/dt x = ...`, or solve constant parameters with `kalman`",
                    );
                self.err(d);
            }
            return;
        }
        let first = dr.states.states.first().map(|x| x.2).or(dr.states.equations.first().map(|e| e.3));
        let here = first.unwrap_or(s.name.span);
        if !dr.st.source.is_time() && !dr.source_failed {
            let d = Diagnostic::error(Kind::Stage, "states evolve over a time series")
                .at(here, "a state")
                .with_label(s.name.span, "this stage has no `over t in A .. B step DT`")
                .with_help(
                    "write the stage as `stage NAME over t in 0 s .. 1 h step 10 ms { ... }`, or on a recording's samples: `stage NAME on RECORDING { ... }`",
                );
            self.err(d);
        }
        if !uses_ekf {
            let d = Diagnostic::error(Kind::Stage, "a stage with states is solved by `solve ekf`")
                .at(dr.solve_seen.unwrap_or(s.name.span), format!("`{}`", dr.st.solver.kind().name()))
                .with_label(here, "a state")
                .with_help("add `solve ekf` (an extended Kalman filter and smoother)");
            self.err(d);
        }
        for (sl, span) in &dr.estimated {
            let g = self.slots[*sl].group;
            if self.groups[g].state {
                let d = Diagnostic::error(Kind::Stage, format!("`{}` is a state", self.groups[g].name))
                    .at(*span, "listed in `estimate`")
                    .with_note("the filter estimates every state; `estimate` lists the constant parameters");
                self.err(d);
            }
        }
        let states = std::mem::take(&mut dr.states.states);
        let equations = std::mem::take(&mut dr.states.equations);
        // One form for the whole stage: the step integrates every rate or
        // maps every value, not a mixture.
        let kind = equations.first().map(|e| e.0);
        if let Some((k0, _, _, s0)) = equations.first()
            && let Some((_, _, _, s1)) = equations.iter().find(|e| e.0 != *k0)
        {
            let d = Diagnostic::error(Kind::Stage, "a stage's state equations are all `d/dt` or all `next`")
                .at(*s1, "this one")
                .with_label(*s0, "differs from this one")
                .with_note("`d/dt` equations are integrated over the step together; `next` ones map the step");
            self.err(d);
        }
        let scope = self.stage_scope(&dr.sc, false, "a state equation");
        let mut defs: Vec<Option<Expr>> = vec![None; states.len()];
        for (k, target, value, span) in &equations {
            let pos = match dr.sc.names.get(&target.name) {
                Some(Local::Param(g)) => states.iter().position(|(sg, _, _)| sg == g),
                _ => None,
            };
            let Some(pos) = pos else {
                let mut d = Diagnostic::error(Kind::Name, format!("`{}` is not a state of this stage", target.name))
                    .at(target.span, "not a state");
                let names: Vec<&str> = states.iter().map(|(g, _, _)| self.groups[*g].name.as_str()).collect();
                if let Some(c) = suggest::closest(&target.name, names.iter().copied()) {
                    d = d.with_help(format!("did you mean `{c}`?"));
                } else if names.is_empty() {
                    d = d.with_help(format!("declare it: `state {} = ...`", target.name));
                }
                self.err(d);
                continue;
            };
            if defs[pos].is_some() {
                let d =
                    Diagnostic::error(Kind::Stage, format!("`{}` has two equations", target.name)).at(*span, "again");
                self.err(d);
                continue;
            }
            let g = &self.groups[states[pos].0];
            let (gdim, glen, scalar) = (g.dim, g.len, g.labels.is_empty());
            let Some((ir, ty)) = self.expr(value, &scope) else { continue };
            let want = if scalar { Shape::Scalar } else { Shape::Vector(glen) };
            if ty.shape != want && !(ty.shape == Shape::Scalar && ty.zero) {
                let d = Diagnostic::error(
                    Kind::Shape,
                    format!("the equation of `{}` must be {want}, as the state is", target.name),
                )
                .at(value.span, format!("{}", ty.shape));
                self.err(d);
                continue;
            }
            let (dim, what) = match k {
                ast::DynamicsKind::Continuous => (gdim.per(Dim::TIME), "the state's rate"),
                ast::DynamicsKind::Discrete => (gdim, "the state's next value"),
            };
            if !self.expect_dim(value.span, &ty, dim, what) {
                continue;
            }
            // A bare `0` for a vector state: zero in every component.
            let ir = if ty.shape == Shape::Scalar && want != Shape::Scalar {
                Expr::Lit(Val::Vector(vec![0.0; glen]))
            } else {
                ir
            };
            defs[pos] = Some(ir);
        }
        let mut out = Vec::new();
        for ((g, noise, span), def) in states.into_iter().zip(defs) {
            let group = &self.groups[g];
            let (name, gdim, glen, labelled) = (group.name.clone(), group.dim, group.len, !group.labels.is_empty());
            let (noise, noise_form) = match &noise {
                None => (vec![0.0; glen], NoiseForm::PerStep),
                Some(e) => {
                    let Some((v, d, ty)) = self.const_expr(e, &Scope::constant("a state's process noise")) else {
                        continue;
                    };
                    let density = gdim.per(ROOT_TIME);
                    let form = if ty.zero || d == gdim {
                        NoiseForm::PerStep
                    } else if d == density {
                        NoiseForm::Density
                    } else {
                        let msg = format!("the process noise of `{name}` is in {d}");
                        let d = Diagnostic::error(Kind::Unit, msg).at(e.span, format!("in {d}")).with_note(format!(
                            "a density is in {density} (the state's unit per root second, e.g. `/sqrt(Hz)`), \
                                 a standard deviation per step in {gdim}"
                        ));
                        self.err(d);
                        continue;
                    };
                    let Some(vals) = self.per_element(&v, glen, e.span, "process noise", labelled) else { continue };
                    if let Some(bad) = vals.iter().find(|x| !x.is_finite() || **x < 0.0) {
                        let d = Diagnostic::error(Kind::Value, format!("the process noise of `{name}` is {bad}"))
                            .at(e.span, "must be finite and at least 0");
                        self.err(d);
                        continue;
                    }
                    (vals, form)
                }
            };
            let Some(equation) = def else {
                if !equations.iter().any(|e| e.1.name == name) {
                    let d = Diagnostic::error(Kind::Stage, format!("state `{name}` has no equation"))
                        .at(span, "declared here")
                        .with_help(format!("say how it evolves: `d/dt {name} = ...` or `next {name} = ...`"));
                    self.err(d);
                }
                continue;
            };
            out.push(StateDef { group: g, equation, noise, noise_form, span });
        }
        let kind = match kind {
            Some(ast::DynamicsKind::Discrete) => DynamicsKind::Discrete,
            _ => DynamicsKind::Continuous,
        };
        dr.st.dynamics = Some(Dynamics { kind, states: out });
    }
}
