//! Model-level declarations: constants, parameters, lets, measured channels,
//! functions and the simulate block.

use super::types::{Shape, Ty};
use super::*;
use crate::base::units::Unit;
use crate::lang::ir::Env;
use crate::lang::ir::interp::eval_const;

/// The most unknowns (parameter scalars) a model may declare, stage-local
/// ones included (language.md section 19). A stage holds its information
/// and covariance as dense n x n matrices and factors them (O(n^3)): at
/// 4,096 one such matrix is 128 MiB and a factorisation tens of seconds,
/// where the reference model has 18.
pub const MAX_UNKNOWNS: usize = 4096;

impl<'a> Checker<'a> {
    pub(super) fn env(&self) -> Env<'_> {
        Env { lets: &self.lets, fns: &self.fns }
    }

    /// Evaluates a constant expression.
    pub(super) fn const_expr(&mut self, e: &ast::Expr, scope: &Scope) -> Option<(Val<f64>, Dim, Ty)> {
        let (ir, ty) = self.expr(e, scope)?;
        if !ty.constant {
            let d = Diagnostic::error(Kind::Value, format!("{} must be a constant", scope.what))
                .at(e.span, "depends on parameters, controls or data");
            self.err(d);
            return None;
        }
        if ty.shape == Shape::Bool {
            let d = Diagnostic::error(Kind::Shape, format!("{} must be a number, not a condition", scope.what))
                .at(e.span, "a condition");
            self.err(d);
            return None;
        }
        match eval_const(&ir, self.env()) {
            Ok(v) => {
                if v.elems().iter().any(|x| !x.is_finite()) {
                    let d = Diagnostic::error(Kind::Value, format!("{} is not finite", scope.what))
                        .at(e.span, "evaluates to NaN or infinity");
                    self.err(d);
                    return None;
                }
                Some((v, ty.dim, ty))
            }
            Err(err) => {
                self.err(Diagnostic::bug(format!("constant evaluation failed: {err:?}")).at(e.span, "here"));
                None
            }
        }
    }

    /// A constant scalar of dimension `dim`, in SI.
    pub(super) fn const_scalar(&mut self, e: &ast::Expr, dim: Dim, what: &'static str) -> Option<f64> {
        let (v, d, ty) = self.const_expr(e, &Scope::constant(what))?;
        let Val::Scalar(x) = v else {
            let d = Diagnostic::error(Kind::Shape, format!("{what} must be a scalar")).at(e.span, "not a scalar");
            self.err(d);
            return None;
        };
        if !ty.fits(dim) {
            self.err(unit_mismatch(e.span, what, dim, d));
            return None;
        }
        Some(x)
    }

    pub(super) fn const_value(&mut self, i: usize) -> Option<(Val<f64>, Dim)> {
        match &self.consts[i] {
            Lazy::Done(v) => return v.clone(),
            Lazy::Active => {
                let decl = self.const_decls[i];
                let d = Diagnostic::error(Kind::Name, format!("constant `{}` depends on itself", decl.name.name))
                    .at(decl.name.span, "defined in terms of itself");
                self.err(d);
                self.consts[i] = Lazy::Done(None);
                return None;
            }
            Lazy::Pending => {}
        }
        self.consts[i] = Lazy::Active;
        let decl = self.const_decls[i];
        let over = self.overrides.iter().find(|(n, _)| n.name == decl.name.name).map(|(_, e)| e.clone());
        let r = match over {
            Some(e) => {
                // The override must keep the constant's unit and shape.
                let declared = self.const_expr(&decl.value, &Scope::constant("a constant"));
                let new = self.const_expr(&e, &Scope::constant("a `--set` value"));
                match (declared, new) {
                    (Some((dv, dd, dt)), Some((nv, nd, nt))) => {
                        if dv.shape() != nv.shape() || (!nt.fits(dd) && !dt.zero) {
                            // A bare `0` fits any unit: only its shape binds.
                            let want = if dt.zero { dt.shape.to_string() } else { dt.describe() };
                            let mut d = Diagnostic::error(
                                Kind::Unit,
                                format!("`--set {}` must be {want}, like its declaration", decl.name.name),
                            )
                            .at(e.span, nt.describe().to_string())
                            .with_label(decl.value.span, "declared here");
                            // A bare number for a value declared with a unit:
                            // the fix is the declaration's unit.
                            if let (None, Some(u)) = (literal_unit(&e), literal_unit(&decl.value))
                                && dv.shape() == nv.shape()
                            {
                                let (value, unit) = (self.sources.snippet(e.span), self.sources.snippet(u.span));
                                d = d.with_help(format!(
                                    "give the unit, such as `--set \"{}={value} {unit}\"`",
                                    decl.name.name
                                ));
                            }
                            self.err(d);
                            None
                        } else {
                            Some((nv, if nt.zero { dd } else { nd }))
                        }
                    }
                    _ => None,
                }
            }
            None => self.const_expr(&decl.value, &Scope::constant("a constant")).map(|(v, d, _)| (v, d)),
        };
        if let Lazy::Active = self.consts[i] {
            self.consts[i] = Lazy::Done(r.clone());
        }
        match &self.consts[i] {
            Lazy::Done(v) => v.clone(),
            _ => r,
        }
    }

    pub(super) fn let_type(&mut self, i: usize) -> Option<Ty> {
        match &self.let_types[i] {
            Lazy::Done(t) => return *t,
            Lazy::Active => {
                let decl = self.let_decls[i].decl;
                let d = Diagnostic::error(Kind::Name, format!("`{}` is defined in terms of itself", decl.name.name))
                    .at(decl.name.span, "cyclic definition");
                self.err(d);
                self.let_types[i] = Lazy::Done(None);
                return None;
            }
            Lazy::Pending => {}
        }
        self.let_types[i] = Lazy::Active;
        let decl = self.let_decls[i].decl;
        let r = self.expr(&decl.value, &Scope::model("a model-level binding"));
        let ty = r.map(|(ir, ty)| {
            self.lets[i] = ir;
            ty
        });
        if let Lazy::Active = self.let_types[i] {
            self.let_types[i] = Lazy::Done(ty);
        }
        match &self.let_types[i] {
            Lazy::Done(t) => *t,
            _ => ty,
        }
    }

    /// Checks a parameter declaration and allocates its slots.
    /// At most [`MAX_UNKNOWNS`] slots in all: checked before they are made.
    pub(super) fn param_group(&mut self, i: usize) {
        let decl = self.param_decls[i];
        self.declare_group(decl, None);
    }

    /// Shared by model-level and stage-local parameters. Returns the group.
    pub(super) fn declare_group(&mut self, decl: &ast::ParamDecl, stage: Option<usize>) -> Option<usize> {
        let labels = self.labels(decl.labels.as_ref(), &decl.name.name)?;
        let n = labels.len().max(1);
        if self.slots.len() + n > MAX_UNKNOWNS {
            let d = Diagnostic::error(
                Kind::Value,
                format!("too many unknowns: at most {MAX_UNKNOWNS} in a model, stage parameters included"),
            )
            .at(decl.name.span, format!("{n} more, after {}", self.slots.len()))
            .with_note("a stage's information and covariance are dense matrices of n x n unknowns");
            self.err(d);
            return None;
        }
        let init = self.const_expr(&decl.init, &Scope::constant("a parameter's initial value"));
        let (init_vals, mut dim, init_ty) = match init {
            Some((v, dim, ty)) => match self.per_element(&v, n, decl.init.span, "initial value", !labels.is_empty()) {
                Some(vals) => (vals, dim, ty),
                None => return None,
            },
            None => return None,
        };
        // A bare-zero initial value without `show` takes its unit from the
        // prior or the bounds.
        if init_ty.zero && decl.show.is_none() {
            let hint = decl.prior.as_ref().or(decl.bounds.as_ref().map(|b| &b.1));
            if let Some(e) = hint
                && let Some((_, d, t)) = self.const_expr(e, &Scope::constant("a prior standard deviation"))
                && !t.zero
            {
                dim = d;
            }
        }
        let show = match &decl.show {
            Some(u) => {
                let unit = self.resolve_unit(u)?;
                // A bare zero takes the unit the parameter is shown in; a
                // prior or bound with a unit of its own then contradicts
                // the `show`, which is what sets the parameter's unit.
                if init_ty.zero {
                    let hint =
                        decl.prior.as_ref().map(|p| (p, "prior")).or(decl.bounds.as_ref().map(|b| (&b.1, "bound")));
                    if let Some((e, what)) = hint
                        && let Some((_, d, t)) = self.const_expr(e, &Scope::constant("a prior standard deviation"))
                        && !t.zero
                        && d != unit.dim
                    {
                        let name = &decl.name.name;
                        let d = Diagnostic::error(
                            Kind::Unit,
                            format!("`show {}` does not fit `{name}`, whose {what} is in {d}", unit.text),
                        )
                        .at(u.span, format!("this unit is {}", unit.dim))
                        .with_label(e.span, format!("the {what} is in {d}"))
                        .with_note(format!("a bare `0` takes its unit from `show`, so `{name}` is in {}", unit.dim))
                        .with_help(format!("for `{name}` in {d}, show it in a unit of {d}, as its {what} is"));
                        self.err(d);
                        return None;
                    }
                    dim = unit.dim;
                }
                if unit.dim != dim {
                    let d = Diagnostic::error(
                        Kind::Unit,
                        format!("`show {}` does not fit `{}`, which is in {}", unit.text, decl.name.name, dim),
                    )
                    .at(u.span, format!("this unit is {}", unit.dim))
                    .with_label(decl.init.span, format!("the initial value is in {dim}"));
                    self.err(d);
                    return None;
                }
                unit
            }
            None => Unit::si(dim),
        };
        let prior = match &decl.prior {
            Some(p) => {
                let (v, pd, pt) = self.const_expr(p, &Scope::constant("a prior standard deviation"))?;
                if !pt.fits(dim) {
                    self.err(unit_mismatch(p.span, "the prior standard deviation", dim, pd));
                    return None;
                }
                let vals = self.per_element(&v, n, p.span, "prior", !labels.is_empty())?;
                if vals.iter().any(|s| *s <= 0.0) {
                    let d = Diagnostic::error(Kind::Value, "a prior standard deviation must be positive")
                        .at(p.span, "not positive");
                    self.err(d);
                    return None;
                }
                Some(vals)
            }
            None => None,
        };
        let bounds = match &decl.bounds {
            Some((lo, hi, span)) => {
                let l = self.const_expr(lo, &Scope::constant("a lower bound"));
                let h = self.const_expr(hi, &Scope::constant("an upper bound"));
                let (l, h) = (l?, h?);
                for (e, d, t) in [(lo, l.1, l.2), (hi, h.1, h.2)] {
                    if !t.fits(dim) {
                        self.err(unit_mismatch(e.span, "a bound", dim, d));
                        return None;
                    }
                }
                let lv = self.per_element(&l.0, n, lo.span, "bound", !labels.is_empty())?;
                let hv = self.per_element(&h.0, n, hi.span, "bound", !labels.is_empty())?;
                for k in 0..n {
                    if lv[k] >= hv[k] {
                        let d = Diagnostic::error(Kind::Value, "the lower bound must be below the upper bound")
                            .at(*span, "empty interval");
                        self.err(d);
                        return None;
                    }
                    if init_vals[k] < lv[k] || init_vals[k] > hv[k] {
                        let d = Diagnostic::error(Kind::Value, "the initial value lies outside the bounds")
                            .at(decl.init.span, "outside")
                            .with_label(*span, "bounds");
                        self.err(d);
                        return None;
                    }
                }
                Some((lv, hv))
            }
            None => None,
        };
        let g = self.groups.len();
        let first = self.slots.len();
        for k in 0..n {
            let name =
                if labels.is_empty() { decl.name.name.clone() } else { format!("{}[{}]", decl.name.name, labels[k]) };
            self.slots.push(SlotInfo {
                name,
                group: g,
                init: init_vals[k],
                prior_sigma: prior.as_ref().map(|p| p[k]),
                bounds: bounds.as_ref().map(|(l, h)| (l[k], h[k])),
            });
        }
        self.groups.push(ParamGroup {
            name: decl.name.name.clone(),
            labels,
            first,
            len: n,
            dim,
            show,
            fixed: decl.fixed.is_some(),
            stage,
            state: false,
            span: decl.name.span,
        });
        Some(g)
    }

    /// Element labels of a group: `[x, y, z]` or `[1..5]`.
    pub(super) fn labels(&mut self, labels: Option<&ast::Labels>, owner: &str) -> Option<Vec<String>> {
        match labels {
            None => Some(Vec::new()),
            Some(ast::Labels::List(ids)) => {
                let mut out: Vec<String> = Vec::new();
                for id in ids {
                    if out.contains(&id.name) {
                        let d =
                            Diagnostic::error(Kind::Name, format!("label `{}` appears twice in `{owner}`", id.name))
                                .at(id.span, "repeated label");
                        self.err(d);
                        return None;
                    }
                    out.push(id.name.clone());
                }
                Some(out)
            }
            Some(ast::Labels::Range { start, end, span }) => {
                if end < start || end - start >= 10_000 {
                    let d = Diagnostic::error(Kind::Value, "a label range must run upwards over at most 10000 labels")
                        .at(*span, "bad range");
                    self.err(d);
                    return None;
                }
                Some((*start..=*end).map(|k| k.to_string()).collect())
            }
        }
    }

    /// Broadcasts a scalar, or checks a vector has one value per element.
    pub(super) fn per_element(
        &mut self,
        v: &Val<f64>,
        n: usize,
        span: Span,
        what: &str,
        labelled: bool,
    ) -> Option<Vec<f64>> {
        match v {
            Val::Scalar(x) => Some(vec![*x; n]),
            Val::Vector(xs) if labelled && xs.len() == n => Some(xs.clone()),
            _ => {
                let msg = if labelled {
                    format!("the {what} must be a scalar or a {n}-vector, one value per label")
                } else {
                    format!("the {what} of a parameter without labels must be a scalar")
                };
                let (r, c) = v.shape();
                let found = match v {
                    Val::Vector(_) => format!("a {r}-vector"),
                    Val::Matrix { .. } => format!("a {r}x{c} matrix"),
                    Val::Scalar(_) => "a scalar".into(),
                };
                self.err(Diagnostic::error(Kind::Shape, msg).at(span, found));
                None
            }
        }
    }

    pub(super) fn channel_type(&mut self, i: usize) -> Option<Ty> {
        match &self.channel_types[i] {
            Lazy::Done(t) => return *t,
            Lazy::Active => {
                let decl = self.measure_decls[i];
                let d = Diagnostic::error(Kind::Name, format!("the model of `{}` refers to itself", decl.name.name))
                    .at(decl.name.span, "cyclic measurement model");
                self.err(d);
                self.channel_types[i] = Lazy::Done(None);
                return None;
            }
            Lazy::Pending => {}
        }
        self.channel_types[i] = Lazy::Active;
        let decl = self.measure_decls[i];
        let ty = self.measure(decl);
        self.channel_types[i] = Lazy::Done(ty);
        ty
    }

    /// Checks a measurement declaration. Always pushes a channel (a
    /// placeholder on error) so that channel indices match declarations.
    fn measure(&mut self, decl: &ast::MeasureDecl) -> Option<Ty> {
        let r = self.measure_inner(decl);
        if r.is_none() {
            self.channels.push(Channel {
                name: decl.name.name.clone(),
                labels: Vec::new(),
                unit: Unit::si(Dim::NONE),
                show: Unit::si(Dim::NONE),
                model: None,
                noise: None,
                span: decl.name.span,
            });
        }
        r
    }

    fn measure_inner(&mut self, decl: &ast::MeasureDecl) -> Option<Ty> {
        let labels = self.labels(decl.labels.as_ref(), &decl.name.name);
        let unit = self.resolve_unit(&decl.unit);
        let (labels, unit) = (labels?, unit?);
        let want = if labels.is_empty() { Shape::Scalar } else { Shape::Vector(labels.len()) };
        // A channel without a model is known only from recorded data.
        let Some(value) = &decl.value else {
            let noise = match &decl.noise {
                Some((sigma, rate)) => Some(self.noise(sigma, rate, unit.dim)?),
                None => None,
            };
            let show = self.channel_show(decl, &unit)?;
            let ty = Ty::new(want, unit.dim, false);
            self.channels.push(Channel {
                name: decl.name.name.clone(),
                labels,
                unit,
                show,
                model: None,
                noise,
                span: decl.name.span,
            });
            return Some(ty);
        };
        let (ir, ty) = self.expr(value, &Scope::model("a measurement model"))?;
        if ty.shape != want {
            let d = Diagnostic::error(
                Kind::Shape,
                format!("`{}` is declared as {want} but its model is {}", decl.name.name, ty.shape),
            )
            .at(value.span, format!("{}", ty.shape))
            .with_label(decl.name.span, format!("{want}"));
            self.err(d);
            return None;
        }
        if ty.dim != unit.dim {
            let d = Diagnostic::error(
                Kind::Unit,
                format!("`{}` is declared in {} but its model is in {}", decl.name.name, unit.text, ty.dim),
            )
            .at(value.span, format!("in {}", ty.dim))
            .with_label(decl.unit.span, format!("{} is {}", unit.text, unit.dim));
            self.err(d);
            return None;
        }
        let noise = match &decl.noise {
            Some((sigma, rate)) => Some(self.noise(sigma, rate, unit.dim)?),
            None => None,
        };
        let show = self.channel_show(decl, &unit)?;
        self.channels.push(Channel {
            name: decl.name.name.clone(),
            labels,
            unit,
            show,
            model: Some(ir),
            noise,
            span: decl.name.span,
        });
        Some(ty)
    }

    fn channel_show(&mut self, decl: &ast::MeasureDecl, unit: &Unit) -> Option<Unit> {
        let Some(u) = &decl.show else { return Some(unit.clone()) };
        let s = self.resolve_unit(u)?;
        if s.dim != unit.dim {
            let d = Diagnostic::error(
                Kind::Unit,
                format!("`show {}` does not fit `{}`, which is in {}", s.text, decl.name.name, unit.text),
            )
            .at(u.span, format!("this unit is {}", s.dim));
            self.err(d);
            return None;
        }
        Some(s)
    }

    pub(super) fn noise(&mut self, sigma: &ast::Expr, rate: &ast::Expr, dim: Dim) -> Option<Noise> {
        let s = self.const_scalar(sigma, dim, "a noise standard deviation");
        let r = self.const_scalar(rate, Dim::TIME.inv(), "a sample rate");
        let (s, r) = (s?, r?);
        if s < 0.0 {
            self.err(
                Diagnostic::error(Kind::Value, "a noise standard deviation cannot be negative")
                    .at(sigma.span, "negative"),
            );
            return None;
        }
        if r <= 0.0 {
            self.err(Diagnostic::error(Kind::Value, "a sample rate must be positive").at(rate.span, "not positive"));
            return None;
        }
        Some(Noise { sigma: s, rate: r })
    }

    /// Resolves the names of a function body once, so that functions nobody
    /// calls are still checked for unknown names.
    pub(super) fn check_fn_names(&mut self, i: usize) {
        let decl = self.fn_decls[i];
        let mut seen: Vec<&str> = Vec::new();
        for p in &decl.params {
            if seen.contains(&p.name.as_str()) {
                let d = Diagnostic::error(Kind::Name, format!("parameter `{}` appears twice", p.name))
                    .at(p.span, "repeated");
                self.err(d);
            }
            seen.push(&p.name);
        }
        let key = (i, vec![None; decl.params.len()], false);
        if !self.fn_memo.contains_key(&key) {
            self.instantiate(i, &vec![None; decl.params.len()], Ctx::Stage, decl.name.span);
        }
    }

    /// Checks a call of user function `i` with argument types `args`.
    /// Bodies are checked once per distinct argument types.
    pub(super) fn instantiate(&mut self, i: usize, args: &[Option<Ty>], ctx: Ctx, call: Span) -> Option<Ty> {
        let key = (i, args.to_vec(), ctx == Ctx::Const);
        if let Some(t) = self.fn_memo.get(&key) {
            return *t;
        }
        let decl = self.fn_decls[i];
        if self.fn_stack.contains(&i) {
            let d = Diagnostic::error(Kind::Name, format!("function `{}` calls itself", decl.name.name))
                .at(call, "recursive call")
                .with_note("functions are expanded inline, so they cannot be recursive");
            self.err(d);
            return None;
        }
        self.fn_stack.push(i);
        let mut frame = FnFrame {
            args: decl.params.iter().map(|p| p.name.clone()).zip(args.iter().copied()).collect(),
            lets: Vec::new(),
        };
        let mut let_irs = Vec::new();
        let mut ok = args.iter().all(|a| a.is_some());
        for l in &decl.lets {
            let scope = Scope::in_function(ctx, &frame, "a binding");
            let r = self.expr(&l.value, &scope);
            let ty = r.map(|(ir, ty)| {
                let_irs.push(ir);
                ty
            });
            if ty.is_none() {
                ok = false;
                let_irs.push(Expr::Lit(Val::Scalar(0.0)));
            }
            frame.lets.push((l.name.name.clone(), ty));
        }
        let scope = Scope::in_function(ctx, &frame, "a function body");
        let body = self.expr(&decl.body, &scope);
        self.fn_stack.pop();
        let ty = match body {
            Some((ir, ty)) if ok => {
                self.fns[i] = FnDef { name: decl.name.name.clone(), arity: decl.params.len(), lets: let_irs, body: ir };
                Some(ty)
            }
            _ => None,
        };
        self.fn_memo.insert(key, ty);
        ty
    }

    /// The model-level `simulate` block(s): truth values, noise, seed.
    pub(super) fn simulate(&mut self, sims: &[&ast::SimulateDecl]) -> Simulate {
        let mut sim = Simulate {
            truth: self.slots.iter().map(|s| s.init).collect(),
            declared: vec![false; self.slots.len()],
            noise: Vec::new(),
            seed: 0,
            samples: Samples::Averaged,
            equivalent: None,
        };
        if sims.len() > 1 {
            let d = Diagnostic::error(Kind::Name, "more than one model-level `simulate` block")
                .at(sims[1].span, "second block")
                .with_label(sims[0].span, "first block");
            self.err(d);
        }
        for s in sims.iter().take(1) {
            let (noise, samples, _) = self.sim_items(s, &mut sim, true);
            sim.noise = noise;
            if let Some(m) = samples {
                sim.samples = m;
            }
        }
        sim
    }

    /// Items of a simulate block. Truth values and the seed are only allowed
    /// at model level.
    pub(super) fn sim_items(
        &mut self,
        s: &ast::SimulateDecl,
        sim: &mut Simulate,
        model_level: bool,
    ) -> (Vec<(usize, Noise)>, Option<Samples>, Option<usize>) {
        let mut noise = Vec::new();
        let mut samples = None;
        let mut stream = None;
        for item in &s.items {
            match item {
                ast::SimItem::Truth(pr, value) => {
                    if !model_level {
                        let d =
                            Diagnostic::error(Kind::Stage, "truth values belong in the model-level `simulate` block")
                                .at(pr.span, "inside a stage");
                        self.err(d);
                        continue;
                    }
                    let Some(slots) = self.param_ref_slots(pr, None) else { continue };
                    let Some((v, d, t)) = self.const_expr(value, &Scope::constant("a truth value")) else { continue };
                    let g = self.slots[slots[0]].group;
                    let dim = self.groups[g].dim;
                    if !t.fits(dim) {
                        self.err(unit_mismatch(value.span, "the truth value", dim, d));
                        continue;
                    }
                    let Some(vals) = self.per_element(&v, slots.len(), value.span, "truth value", slots.len() > 1)
                    else {
                        continue;
                    };
                    for (k, sl) in slots.iter().enumerate() {
                        if sim.declared[*sl] {
                            let d = Diagnostic::error(
                                Kind::Value,
                                format!("truth of `{}` is set twice", self.slots[*sl].name),
                            )
                            .at(pr.span, "set again");
                            self.err(d);
                        }
                        sim.truth[*sl] = vals[k];
                        sim.declared[*sl] = true;
                    }
                }
                ast::SimItem::Noise { channel, sigma, rate, .. } => {
                    let Some((Entry::Channel(c), _)) = self.names.get(&channel.name).copied() else {
                        let scope = Scope::model("a noise declaration");
                        self.unknown_name(channel, &scope, "measured channel");
                        continue;
                    };
                    let Some(ch) = self.channels.get(c) else { continue };
                    let dim = ch.unit.dim;
                    if let Some(n) = self.noise(sigma, rate, dim) {
                        noise.push((c, n));
                    }
                }
                ast::SimItem::Seed(v, span) => {
                    if model_level {
                        sim.seed = *v;
                    } else {
                        let d = Diagnostic::error(Kind::Stage, "the seed belongs in the model-level `simulate` block")
                            .at(*span, "inside a stage")
                            .with_note("each stage draws its own counter-based stream from the model seed");
                        self.err(d);
                    }
                }
                ast::SimItem::Stream(s) => {
                    if model_level {
                        let d = Diagnostic::error(Kind::Stage, "`stream` belongs in a stage's `simulate` block")
                            .at(s.span, "at model level");
                        self.err(d);
                    } else {
                        match self.stage_names.get(&s.name).copied() {
                            Some((i, _)) => stream = Some(i),
                            None => {
                                let d = Diagnostic::error(Kind::Stage, format!("unknown stage `{}`", s.name))
                                    .at(s.span, "not declared");
                                self.err(d);
                            }
                        }
                    }
                }
                ast::SimItem::Equivalent { channel, stage, span } => {
                    if !model_level {
                        let d =
                            Diagnostic::error(Kind::Stage, "`equivalent` belongs in the model-level `simulate` block")
                                .at(*span, "inside a stage")
                                .with_note("it says how the run summary shows the errors of every stage");
                        self.err(d);
                    } else if sim.equivalent.is_some() {
                        self.err(Diagnostic::error(Kind::Value, "`equivalent` is declared twice").at(*span, "again"));
                    } else {
                        sim.equivalent = self.equivalent(channel, stage);
                    }
                }
                ast::SimItem::Samples(mode) => match mode.name.as_str() {
                    "averaged" => samples = Some(Samples::Averaged),
                    "kept" => samples = Some(Samples::Kept),
                    _ => {
                        let d = Diagnostic::error(Kind::Value, format!("unknown sampling mode `{}`", mode.name))
                            .at(mode.span, "expected `averaged` or `kept`");
                        self.err(d);
                    }
                },
            }
        }
        (noise, samples, stream)
    }

    /// `equivalent CH in S`: a measured channel and a schedule stage that
    /// reads it (its rows are where the changes are measured).
    fn equivalent(&mut self, channel: &ast::Ident, stage: &ast::Ident) -> Option<(usize, usize)> {
        let Some((Entry::Channel(c), _)) = self.names.get(&channel.name).copied() else {
            self.unknown_name(channel, &Scope::model("an `equivalent` declaration"), "measured channel");
            return None;
        };
        let Some((s, _)) = self.stage_names.get(&stage.name).copied() else {
            let mut d = Diagnostic::error(Kind::Stage, format!("unknown stage `{}`", stage.name))
                .at(stage.span, "not declared");
            if let Some(k) = crate::base::suggest::closest(&stage.name, self.stage_names.keys().map(String::as_str)) {
                d = d.with_help(format!("did you mean `{k}`?"));
            }
            self.err(d);
            return None;
        };
        if self.failed_stages.contains(&s) {
            return None;
        }
        let st = self.stages.get(s)?;
        if !matches!(st.source, StageSource::Schedule { .. }) {
            let d = Diagnostic::error(Kind::Stage, format!("stage `{}` does not run on a schedule", stage.name))
                .at(stage.span, "not a schedule stage")
                .with_note("equivalent errors are the largest changes over the rows of a schedule");
            self.err(d);
            return None;
        }
        if !st.channels.contains(&c) {
            let d = Diagnostic::error(Kind::Stage, format!("stage `{}` does not read `{}`", stage.name, channel.name))
                .at(channel.span, "not read by that stage");
            self.err(d);
            return None;
        }
        Some((c, s))
    }

    /// The slots a parameter reference names (`b`, `b[x]`, `theta0[2, 3]`).
    /// `stage` adds that stage's local parameters to the search.
    pub(super) fn param_ref_slots(&mut self, pr: &ast::ParamRef, stage: Option<&StageScope>) -> Option<Vec<usize>> {
        let g = match stage.and_then(|s| s.names.get(&pr.name.name)) {
            Some(Local::Param(g)) => *g,
            Some(_) => {
                let d = Diagnostic::error(Kind::Name, format!("`{}` is not a parameter", pr.name.name))
                    .at(pr.name.span, "a local binding");
                self.err(d);
                return None;
            }
            None => match self.names.get(&pr.name.name).copied() {
                Some((Entry::Param(_), _)) => self.global_group(&pr.name.name)?,
                Some((Entry::Poisoned, _)) => return None,
                Some((e, _)) => {
                    let d =
                        Diagnostic::error(Kind::Name, format!("`{}` is {}, not a parameter", pr.name.name, e.what()))
                            .at(pr.name.span, "not a parameter");
                    self.err(d);
                    return None;
                }
                None => {
                    let mut cands: Vec<String> = self.groups.iter().map(|g| g.name.clone()).collect();
                    if let Some(s) = stage {
                        cands.extend(
                            s.names.iter().filter(|(_, l)| matches!(l, Local::Param(_))).map(|(n, _)| n.clone()),
                        );
                    }
                    let mut d = Diagnostic::error(Kind::Name, format!("unknown parameter `{}`", pr.name.name))
                        .at(pr.name.span, "not declared");
                    if let Some(s) = suggest::closest(&pr.name.name, cands.iter().map(|s| s.as_str())) {
                        d = d.with_help(format!("did you mean `{s}`?"));
                    }
                    self.err(d);
                    return None;
                }
            },
        };
        let group = &self.groups[g];
        if pr.labels.is_empty() {
            return Some((group.first..group.first + group.len).collect());
        }
        let mut out = Vec::new();
        for l in &pr.labels {
            match group.labels.iter().position(|x| *x == l.name) {
                Some(k) => out.push(group.first + k),
                None => {
                    let mut d = Diagnostic::error(Kind::Name, format!("`{}` has no element `{}`", group.name, l.name))
                        .at(l.span, "unknown label");
                    d = if group.labels.is_empty() {
                        d.with_note(format!("`{}` is a scalar parameter", group.name))
                    } else {
                        d.with_note(format!("its labels are {}", group.labels.join(", ")))
                    };
                    if let Some(s) = suggest::closest(&l.name, group.labels.iter().map(|s| s.as_str())) {
                        d = d.with_help(format!("did you mean `{}[{s}]`?", group.name));
                    }
                    self.err(d);
                    return None;
                }
            }
        }
        Some(out)
    }
}

impl Checker<'_> {
    /// The group of a model-level parameter, if its declaration checked.
    pub(super) fn global_group(&self, name: &str) -> Option<usize> {
        self.groups.iter().position(|g| g.name == name && g.stage.is_none())
    }
}

pub(super) fn unit_mismatch(span: Span, what: &str, want: Dim, found: Dim) -> Diagnostic {
    Diagnostic::error(Kind::Unit, format!("{what} must be in {want}, found {found}"))
        .at(span, format!("in {found}"))
        .with_note(format!("expected a quantity in {want}"))
}
