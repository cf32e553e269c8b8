//! Expressions: name resolution, shapes and dimensions.

use super::decls::unit_mismatch;
use super::types::{Shape, Ty};
use super::*;
use crate::lang::ir::MAX_EXPR_SIZE;
use crate::lang::ir::interp::{Counter, EvalError, Interp, eval_const};
use crate::lang::ir::{BinOp as IBin, Input, Op2};
use crate::lang::syntax::ast::{BinOp, ExprKind, UnOp};

/// Deepest expression nesting (through lets and calls) accepted.
const MAX_DEPTH: usize = 200;

type Typed = Option<(Expr, Ty)>;

impl<'a> Checker<'a> {
    pub(super) fn expr(&mut self, e: &ast::Expr, scope: &Scope) -> Typed {
        if self.fn_stack.len() + self.depth > MAX_DEPTH {
            self.err(
                Diagnostic::error(Kind::Syntax, "expression nested too deeply")
                    .at(e.span, "too deep")
                    .with_help("split it with `let` bindings"),
            );
            return None;
        }
        self.depth += 1;
        let r = self.expr_inner(e, scope);
        self.depth -= 1;
        let (ir, ty) = r?;
        // Fold constant sub-expressions to literals: the IR stays small and
        // tapes start from values, not recipes.
        if ty.constant && !matches!(ir, Expr::Lit(_)) && ty.shape != Shape::Bool {
            match eval_const(&ir, self.env()) {
                Ok(v) => return Some((Expr::Lit(v), ty)),
                Err(EvalError::TooLarge) => {
                    self.too_large(e.span);
                    return None;
                }
                Err(_) => {}
            }
        }
        // A whole expression (not part of one, not inside a function body,
        // which is measured where it is called) is measured after inlining.
        if self.depth == 0 && self.fn_stack.is_empty() && !self.check_size(&ir, e.span) {
            return None;
        }
        Some((ir, ty))
    }

    /// Measures `ir` after inlining against `ir::MAX_EXPR_SIZE`, as a DAG
    /// (each `let`, shared control definition and call with the same
    /// arguments counted once); past it, a located error at `span`.
    pub(super) fn check_size(&mut self, ir: &Expr, span: Span) -> bool {
        if !ir.may_grow() {
            return true;
        }
        let mut emit = Counter::default();
        let mut it = Interp::new(&mut emit, self.env());
        match it.eval(ir) {
            Err(EvalError::TooLarge) => {
                self.too_large(span);
                false
            }
            _ => true,
        }
    }

    fn too_large(&mut self, span: Span) {
        self.err(
            Diagnostic::error(
                Kind::Value,
                format!("this expression is too large after inlining (more than {MAX_EXPR_SIZE} nodes)"),
            )
            .at(span, "grows too large here")
            .with_note("functions, `let`s and stage controls are inlined; a call with the same arguments counts once")
            .with_help("compute the value in fewer steps, or split the model"),
        );
    }

    fn expr_inner(&mut self, e: &ast::Expr, scope: &Scope) -> Typed {
        match &e.kind {
            ExprKind::Number { value, unit } => {
                let (scale, dim) = match unit {
                    Some(u) => {
                        let u = self.resolve_unit(u)?;
                        (u.scale, u.dim)
                    }
                    None => (1.0, Dim::NONE),
                };
                let zero = *value == 0.0 && unit.is_none();
                Some((Expr::Lit(Val::Scalar(value * scale)), Ty { zero, ..Ty::scalar(dim) }))
            }
            ExprKind::Paren(x) => self.expr(x, scope),
            ExprKind::Aggregate { func, args, over } => self.aggregate(e, func, args, over, scope),
            ExprKind::Name { qualifier: Some(stage), name } => self.estimate_ref(stage, name, scope),
            ExprKind::Name { qualifier: None, name } => self.name(name, scope),
            ExprKind::Vector { elems, unit } => self.vector(e, elems, unit.as_ref(), scope),
            ExprKind::Unary { op, expr } => {
                let (ir, ty) = self.expr(expr, scope)?;
                match op {
                    UnOp::Neg => {
                        if ty.shape == Shape::Bool {
                            self.err(
                                Diagnostic::error(Kind::Shape, "cannot negate a condition").at(e.span, "use `not`"),
                            );
                            return None;
                        }
                        Some((Expr::Neg(Box::new(ir)), ty))
                    }
                    UnOp::Not => {
                        if ty.shape != Shape::Bool {
                            let d =
                                Diagnostic::error(Kind::Shape, format!("`not` needs a condition, found {}", ty.shape))
                                    .at(expr.span, "not a condition");
                            self.err(d);
                            return None;
                        }
                        Some((Expr::Not(Box::new(ir)), ty))
                    }
                }
            }
            ExprKind::Binary { op, op_span, lhs, rhs } => {
                let l = self.expr(lhs, scope);
                let r = self.expr(rhs, scope);
                let ((li, lt), (ri, rt)) = (l?, r?);
                self.binary(*op, *op_span, e.span, (li, lt, lhs), (ri, rt, rhs), scope)
            }
            ExprKind::Call { func, args } => self.call(e, func, args, scope),
            ExprKind::Index { base, indices } => self.index(e, base, indices, scope),
            ExprKind::Transpose(x) => {
                let (ir, ty) = self.expr(x, scope)?;
                match ty.shape {
                    Shape::Matrix(r, c) => {
                        Some((Expr::Transpose(Box::new(ir)), Ty { shape: Shape::Matrix(c, r), ..ty }))
                    }
                    s => {
                        let d = Diagnostic::error(Kind::Shape, format!("only matrices can be transposed, found {s}"))
                            .at(x.span, format!("{s}"))
                            .with_help("vectors are columns; use `dot(a, b)` for a'b");
                        self.err(d);
                        None
                    }
                }
            }
        }
    }

    /// A unit error between a dimensionless side and one with a unit: the
    /// constants the dimensionless side reads that have no unit themselves
    /// are where a unit may have been left out (`const g = 9.80665`), so
    /// each gets a label at its declaration, and a lone one that multiplies
    /// the side the unit it would need.
    fn blame_unitless_consts(
        &self,
        mut d: Diagnostic,
        (lhs, ld): (&ast::Expr, Dim),
        (rhs, rd): (&ast::Expr, Dim),
        scope: &Scope,
    ) -> Diagnostic {
        let (side, want) = match (ld.is_none(), rd.is_none()) {
            (true, false) => (lhs, rd),
            (false, true) => (rhs, ld),
            _ => return d,
        };
        let mut found = Vec::new();
        self.unitless_consts(side, scope, &mut found);
        for i in &found {
            let decl = self.const_decls[*i];
            d = d
                .with_label(decl.value.span, format!("`{}` is declared without a unit: dimensionless", decl.name.name));
        }
        if let [i] = found[..]
            && is_factor(side, &self.const_decls[i].name.name)
        {
            let decl = self.const_decls[i];
            let value = self.sources.snippet(decl.value.span);
            d = d.with_help(format!(
                "if `{}` is in {want}, write the unit on its value: `const {} = {value} {want}`",
                decl.name.name, decl.name.name
            ));
        }
        d
    }

    /// The dimensionless constants `e` reads by name, as `name` resolves
    /// names in `scope` (loop variables, function arguments and lets, stage
    /// names shadow them), each once.
    fn unitless_consts(&self, e: &ast::Expr, scope: &Scope, out: &mut Vec<usize>) {
        match &e.kind {
            ExprKind::Name { qualifier: None, name } => {
                let n = name.name.as_str();
                let shadowed = scope.loop_vars.iter().any(|(l, _)| l == n)
                    || scope
                        .frame
                        .is_some_and(|f| f.lets.iter().any(|(l, _)| l == n) || f.args.iter().any(|(a, _)| a == n))
                    || scope.stage.is_some_and(|s| s.names.contains_key(n));
                if shadowed {
                    return;
                }
                if let Some((Entry::Const(i), _)) = self.names.get(n).copied()
                    && let Lazy::Done(Some((_, dim))) = &self.consts[i]
                    && dim.is_none()
                    && !out.contains(&i)
                {
                    out.push(i);
                }
            }
            ExprKind::Name { qualifier: Some(_), .. } | ExprKind::Number { .. } => {}
            ExprKind::Vector { elems, .. } => elems.iter().for_each(|x| self.unitless_consts(x, scope, out)),
            ExprKind::Unary { expr, .. } | ExprKind::Transpose(expr) | ExprKind::Paren(expr) => {
                self.unitless_consts(expr, scope, out)
            }
            ExprKind::Binary { lhs, rhs, .. } => {
                self.unitless_consts(lhs, scope, out);
                self.unitless_consts(rhs, scope, out);
            }
            // A function's unit need not follow its arguments' (`sin(x)`).
            ExprKind::Call { .. } | ExprKind::Aggregate { .. } => {}
            ExprKind::Index { base, .. } => self.unitless_consts(base, scope, out),
        }
    }

    fn name(&mut self, name: &ast::Ident, scope: &Scope) -> Typed {
        let n = name.name.as_str();
        if let Some((_, v)) = scope.loop_vars.iter().find(|(l, _)| l == n) {
            return Some((Expr::Lit(Val::Scalar(*v as f64)), Ty::scalar(Dim::NONE)));
        }
        if let Some(frame) = scope.frame {
            if let Some(k) = frame.lets.iter().rposition(|(l, _)| l == n) {
                let ty = frame.lets[k].1?;
                return Some((Expr::FnLet(k), ty));
            }
            if let Some(k) = frame.args.iter().position(|(a, _)| a == n) {
                let ty = frame.args[k].1?;
                return Some((Expr::Arg(k), ty));
            }
        }
        if let Some(stage) = scope.stage {
            match stage.names.get(n) {
                Some(Local::Let(id, ty)) => return Some((Expr::Let(*id), (*ty)?)),
                Some(Local::Param(g)) => return Some(self.group_ref(*g)),
                Some(Local::Time) => {
                    return Some((Expr::Input(Input::Time), Ty::new(Shape::Scalar, Dim::TIME, false)));
                }
                None => {}
            }
        }
        if n == "pi" {
            return Some((Expr::Lit(Val::Scalar(std::f64::consts::PI)), Ty::scalar(Dim::NONE)));
        }
        let Some((entry, _)) = self.names.get(n).copied() else {
            if Builtin::lookup(n).is_some() {
                let d = Diagnostic::error(Kind::Name, format!("`{n}` is a function"))
                    .at(name.span, "needs arguments")
                    .with_help(format!("call it: `{n}(...)`"));
                self.err(d);
                return None;
            }
            self.unknown_name(name, scope, "name");
            return None;
        };
        match entry {
            Entry::Poisoned => None,
            Entry::Const(i) => {
                let (v, dim) = self.const_value(i)?;
                let shape = shape_of(&v);
                Some((Expr::Lit(v), Ty::new(shape, dim, true)))
            }
            Entry::Param(_) => {
                if scope.ctx == Ctx::Const {
                    self.not_allowed(name, scope, "parameters");
                    return None;
                }
                let g = self.global_group(n)?;
                Some(self.group_ref(g))
            }
            Entry::Control(i) => {
                if scope.ctx == Ctx::Const {
                    self.not_allowed(name, scope, "controls");
                    return None;
                }
                let dim = self.controls[i].dim;
                Some((Expr::Input(Input::Control(i)), Ty::new(Shape::Scalar, dim, false)))
            }
            Entry::Channel(i) => {
                if scope.ctx != Ctx::Stage {
                    let d =
                        Diagnostic::error(Kind::Name, format!("measured data `{n}` can only be used inside a stage"))
                            .at(name.span, format!("not available in {}", scope.what))
                            .with_note(
                                "a model-level expression describes the model; measurements enter through stages",
                            );
                    self.err(d);
                    return None;
                }
                let ty = self.channel_type(i)?;
                let len = self.channels[i].len();
                let scalar = self.channels[i].labels.is_empty();
                Some((Expr::Channel { id: i, len, scalar }, Ty { constant: false, ..ty }))
            }
            Entry::Let(i) => {
                if scope.ctx == Ctx::Const {
                    // A let that happens to be constant is fine.
                    let ty = self.let_type(i)?;
                    if !ty.constant {
                        self.not_allowed(name, scope, "bindings that depend on parameters");
                        return None;
                    }
                    return Some((Expr::Let(i), ty));
                }
                let ty = self.let_type(i)?;
                Some((Expr::Let(i), ty))
            }
            Entry::Fn(_) => {
                let d = Diagnostic::error(Kind::Name, format!("`{n}` is a function"))
                    .at(name.span, "needs arguments")
                    .with_help(format!("call it: `{n}(...)`"));
                self.err(d);
                None
            }
        }
    }

    fn not_allowed(&mut self, name: &ast::Ident, scope: &Scope, what: &str) {
        let d =
            Diagnostic::error(Kind::Value, format!("{} cannot depend on {what} such as `{}`", scope.what, name.name))
                .at(name.span, format!("`{}` is not a constant", name.name));
        self.err(d);
    }

    fn group_ref(&self, g: usize) -> (Expr, Ty) {
        let grp = &self.groups[g];
        let scalar = grp.labels.is_empty();
        let shape = if scalar { Shape::Scalar } else { Shape::Vector(grp.len) };
        (Expr::Params { first: grp.first, len: grp.len, scalar }, Ty::new(shape, grp.dim, false))
    }

    /// `stage.param`: an earlier stage's estimate.
    fn estimate_ref(&mut self, stage: &ast::Ident, name: &ast::Ident, scope: &Scope) -> Typed {
        let Some(st) = scope.stage else {
            let d = Diagnostic::error(Kind::Name, "stage estimates can only be used inside a stage")
                .at(stage.span.to(name.span), "outside a stage");
            self.err(d);
            return None;
        };
        let Some((idx, _)) = self.stage_names.get(&stage.name).copied() else {
            let mut d = Diagnostic::error(Kind::Stage, format!("unknown stage `{}`", stage.name))
                .at(stage.span, "not declared");
            if let Some(s) = suggest::closest(&stage.name, st.earlier.iter().map(|s| s.as_str())) {
                d = d.with_help(format!("did you mean `{s}`?"));
            }
            self.err(d);
            return None;
        };
        if !st.earlier.contains(&stage.name) {
            let d = Diagnostic::error(Kind::Stage, format!("stage `{}` does not come before this one", stage.name))
                .at(stage.span, "declared later (or this stage)")
                .with_note("a stage can only read estimates of the stages declared before it");
            self.err(d);
            return None;
        }
        // A model-level parameter, or one the named stage declares.
        let local = self.groups.iter().position(|g| g.name == name.name && g.stage == Some(idx));
        let Some(g) = self.global_group(&name.name).or(local) else {
            if self.names.get(&name.name).is_some_and(|(e, _)| *e == Entry::Poisoned) {
                return None;
            }
            let mut d = Diagnostic::error(Kind::Name, format!("unknown parameter `{}`", name.name))
                .at(name.span, "not a parameter");
            let cands: Vec<&str> = self.groups.iter().map(|g| g.name.as_str()).collect();
            if let Some(s) = suggest::closest(&name.name, cands) {
                d = d.with_help(format!("did you mean `{}.{s}`?", stage.name));
            }
            self.err(d);
            return None;
        };
        let grp = &self.groups[g];
        let scalar = grp.labels.is_empty();
        let shape = if scalar { Shape::Scalar } else { Shape::Vector(grp.len) };
        Some((Expr::Estimates { stage: idx, first: grp.first, len: grp.len, scalar }, Ty::new(shape, grp.dim, false)))
    }

    fn vector(&mut self, e: &ast::Expr, elems: &[ast::Expr], unit: Option<&ast::UnitExpr>, scope: &Scope) -> Typed {
        if elems.is_empty() {
            self.err(Diagnostic::error(Kind::Shape, "empty vector").at(e.span, "needs at least one element"));
            return None;
        }
        let mut parts = Vec::new();
        let mut failed = false;
        for x in elems {
            match self.expr(x, scope) {
                Some(p) => parts.push((p.0, p.1, x.span)),
                None => failed = true,
            }
        }
        if failed {
            return None;
        }
        let first = parts[0].1;
        let constant = parts.iter().all(|p| p.1.constant);
        let all_zero = parts.iter().all(|p| p.1.zero);
        // The unit of the vector: that of its first element that is not a bare zero.
        let lead = parts.iter().find(|p| !p.1.zero).map(|p| (p.1.dim, p.2)).unwrap_or((first.dim, parts[0].2));
        for (_, t, span) in &parts[1..] {
            if t.shape != first.shape {
                let d = Diagnostic::error(Kind::Shape, "the elements of a vector literal must have the same shape")
                    .at(*span, format!("{}", t.shape))
                    .with_label(parts[0].2, format!("{}", first.shape));
                self.err(d);
                return None;
            }
        }
        for (_, t, span) in &parts {
            if !t.fits(lead.0) {
                let d = Diagnostic::error(Kind::Unit, "the elements of a vector literal must have the same unit")
                    .at(*span, format!("in {}", t.dim))
                    .with_label(lead.1, format!("in {}", lead.0))
                    .with_note("vectors and matrices carry one unit for all their elements");
                self.err(d);
                return None;
            }
        }
        let shape = match first.shape {
            Shape::Scalar => Shape::Vector(parts.len()),
            Shape::Vector(n) => Shape::Matrix(parts.len(), n),
            s => {
                let d = Diagnostic::error(Kind::Shape, format!("a vector literal cannot hold {s}"))
                    .at(parts[0].2, format!("{s}"))
                    .with_note("write scalars for a vector and vectors (rows) for a matrix");
                self.err(d);
                return None;
            }
        };
        let ir = Expr::Vector(parts.into_iter().map(|p| p.0).collect());
        let mut ty = Ty { zero: all_zero && unit.is_none(), ..Ty::new(shape, lead.0, constant) };
        match unit {
            None => Some((ir, ty)),
            Some(u) => {
                let u = self.resolve_unit(u)?;
                ty.dim = ty.dim.times(u.dim);
                Some((Expr::Binary(IBin::Mul, Box::new(Expr::Lit(Val::Scalar(u.scale))), Box::new(ir)), ty))
            }
        }
    }

    fn binary(
        &mut self,
        op: BinOp,
        op_span: Span,
        span: Span,
        (li, lt, lhs): (Expr, Ty, &ast::Expr),
        (ri, rt, rhs): (Expr, Ty, &ast::Expr),
        scope: &Scope,
    ) -> Typed {
        let (ls, rs) = (lhs.span, rhs.span);
        let constant = lt.constant && rt.constant;
        let sym = op.symbol();
        let bools = matches!(op, BinOp::And | BinOp::Or);
        if !bools && (lt.shape == Shape::Bool || rt.shape == Shape::Bool) {
            let d = Diagnostic::error(Kind::Shape, format!("`{sym}` needs numbers, not conditions"))
                .at(op_span, format!("`{sym}`"))
                .with_label(if lt.shape == Shape::Bool { ls } else { rs }, "a condition");
            self.err(d);
            return None;
        }
        let shape_err = |this: &mut Self, msg: String, help: Option<&str>| {
            let mut d = Diagnostic::error(Kind::Shape, msg)
                .at(op_span, format!("`{sym}`"))
                .with_label(ls, format!("{}", lt.shape))
                .with_label(rs, format!("{}", rt.shape));
            if let Some(h) = help {
                d = d.with_help(h);
            }
            this.err(d);
            None
        };
        let mk = |bop: IBin, shape: Shape, dim: Dim| {
            Some((Expr::Binary(bop, Box::new(li.clone()), Box::new(ri.clone())), Ty::new(shape, dim, constant)))
        };
        match op {
            BinOp::Add | BinOp::Sub => {
                if lt.shape != rt.shape {
                    let verb = if op == BinOp::Add { "add" } else { "subtract" };
                    let help = if lt.shape == Shape::Scalar || rt.shape == Shape::Scalar {
                        Some("there is no implicit broadcasting; build the vector explicitly")
                    } else {
                        None
                    };
                    return shape_err(self, format!("cannot {verb} {} and {}", lt.shape, rt.shape), help);
                }
                if !lt.fits(rt.dim) && !rt.fits(lt.dim) {
                    let verb = if op == BinOp::Add { "add" } else { "subtract" };
                    let d = Diagnostic::error(
                        Kind::Unit,
                        format!("cannot {verb} a quantity in {} and one in {}", lt.dim, rt.dim),
                    )
                    .at(span, "units differ")
                    .with_label(ls, format!("in {}", lt.dim))
                    .with_label(rs, format!("in {}", rt.dim));
                    let d = self.blame_unitless_consts(d, (lhs, lt.dim), (rhs, rt.dim), scope);
                    self.err(d);
                    return None;
                }
                let dim = if lt.zero { rt.dim } else { lt.dim };
                let r = mk(if op == BinOp::Add { IBin::Add } else { IBin::Sub }, lt.shape, dim);
                r.map(|(e, t)| (e, Ty { zero: lt.zero && rt.zero, ..t }))
            }
            BinOp::Mul => {
                let dim = lt.dim.times(rt.dim);
                match (lt.shape, rt.shape) {
                    (Shape::Scalar, s) | (s, Shape::Scalar) => mk(IBin::Mul, s, dim),
                    (Shape::Matrix(r, c), Shape::Vector(n)) if c == n => mk(IBin::Mul, Shape::Vector(r), dim),
                    (Shape::Matrix(r, c), Shape::Matrix(r2, c2)) if c == r2 => mk(IBin::Mul, Shape::Matrix(r, c2), dim),
                    (Shape::Vector(_), Shape::Vector(_)) => shape_err(
                        self,
                        "cannot multiply two vectors with `*`".into(),
                        Some("use `dot(a, b)` for the scalar product or `a .* b` element by element"),
                    ),
                    (Shape::Vector(_), Shape::Matrix(..)) => shape_err(
                        self,
                        format!("cannot multiply {} by {}", lt.shape, rt.shape),
                        Some("vectors are columns: write `transpose(M) * v` for v' M"),
                    ),
                    (Shape::Matrix(..), _) | (_, Shape::Matrix(..)) => shape_err(
                        self,
                        format!("cannot multiply {} by {}: inner sizes differ", lt.shape, rt.shape),
                        None,
                    ),
                    _ => shape_err(
                        self,
                        format!("cannot multiply {} by {}", lt.shape, rt.shape),
                        Some("vectors are columns: write `M * v`"),
                    ),
                }
            }
            BinOp::Div => {
                if rt.shape != Shape::Scalar {
                    return shape_err(
                        self,
                        format!("cannot divide by {}", rt.shape),
                        Some("use `./` to divide element by element"),
                    );
                }
                mk(IBin::Div, lt.shape, lt.dim.per(rt.dim))
            }
            BinOp::ElemMul | BinOp::ElemDiv => {
                let shape = match (lt.shape, rt.shape) {
                    (a, b) if a == b => a,
                    (Shape::Scalar, b) => b,
                    (a, Shape::Scalar) => a,
                    _ => {
                        return shape_err(
                            self,
                            format!("`{sym}` needs equal shapes, found {} and {}", lt.shape, rt.shape),
                            None,
                        );
                    }
                };
                if op == BinOp::ElemMul {
                    mk(IBin::ElemMul, shape, lt.dim.times(rt.dim))
                } else {
                    mk(IBin::ElemDiv, shape, lt.dim.per(rt.dim))
                }
            }
            BinOp::Pow | BinOp::ElemPow => {
                if rt.shape != Shape::Scalar {
                    return shape_err(self, format!("the exponent must be a scalar, found {}", rt.shape), None);
                }
                if !rt.dim.is_none() {
                    let d =
                        Diagnostic::error(Kind::Unit, format!("an exponent must be dimensionless, found {}", rt.dim))
                            .at(rs, format!("in {}", rt.dim));
                    self.err(d);
                    return None;
                }
                if op == BinOp::Pow && lt.shape != Shape::Scalar {
                    return shape_err(
                        self,
                        format!("`^` raises scalars, found {}", lt.shape),
                        Some("use `.^` to raise every element"),
                    );
                }
                let dim = if lt.dim.is_none() {
                    Dim::NONE
                } else {
                    let Expr::Lit(Val::Scalar(p)) = &ri else {
                        let d = Diagnostic::error(
                            Kind::Unit,
                            "a quantity with a unit can only be raised to a constant power",
                        )
                        .at(rs, "not a constant")
                        .with_label(ls, format!("in {}", lt.dim));
                        self.err(d);
                        return None;
                    };
                    match lt.dim.pow(*p) {
                        Some(d) => d,
                        None => {
                            let d = Diagnostic::error(Kind::Unit, format!("cannot raise {} to the power {p}", lt.dim))
                                .at(span, "the unit would need a fractional exponent other than 1/2");
                            self.err(d);
                            return None;
                        }
                    }
                };
                mk(if op == BinOp::Pow { IBin::Pow } else { IBin::ElemPow }, lt.shape, dim)
            }
            BinOp::Lt | BinOp::Le | BinOp::Gt | BinOp::Ge | BinOp::Eq | BinOp::Ne => {
                if lt.shape != Shape::Scalar || rt.shape != Shape::Scalar {
                    return shape_err(
                        self,
                        "comparisons need scalars".into(),
                        Some("compare one element at a time, e.g. `abs(theta0[2]) < 1 arcsec`"),
                    );
                }
                if !lt.fits(rt.dim) && !rt.fits(lt.dim) {
                    let d = Diagnostic::error(
                        Kind::Unit,
                        format!("cannot compare a quantity in {} with one in {}", lt.dim, rt.dim),
                    )
                    .at(span, "units differ")
                    .with_label(ls, format!("in {}", lt.dim))
                    .with_label(rs, format!("in {}", rt.dim));
                    let d = self.blame_unitless_consts(d, (lhs, lt.dim), (rhs, rt.dim), scope);
                    self.err(d);
                    return None;
                }
                let c = match op {
                    BinOp::Lt => Op2::Lt,
                    BinOp::Le => Op2::Le,
                    BinOp::Gt => Op2::Gt,
                    BinOp::Ge => Op2::Ge,
                    BinOp::Eq => Op2::Eq,
                    _ => Op2::Ne,
                };
                mk(IBin::Cmp(c), Shape::Bool, Dim::NONE)
            }
            BinOp::And | BinOp::Or => {
                if lt.shape != Shape::Bool || rt.shape != Shape::Bool {
                    let bad = if lt.shape != Shape::Bool { (ls, lt.shape) } else { (rs, rt.shape) };
                    let d = Diagnostic::error(Kind::Shape, format!("`{sym}` joins conditions, found {}", bad.1))
                        .at(bad.0, "not a condition");
                    self.err(d);
                    return None;
                }
                mk(if op == BinOp::And { IBin::And } else { IBin::Or }, Shape::Bool, Dim::NONE)
            }
        }
    }

    fn call(&mut self, e: &ast::Expr, func: &ast::Expr, args: &[ast::Expr], scope: &Scope) -> Typed {
        let ExprKind::Name { qualifier: None, name } = &func.kind else {
            let d = Diagnostic::error(Kind::Name, "only named functions can be called")
                .at(func.span, "not a function name");
            self.err(d);
            return None;
        };
        if let Some(b) = Builtin::lookup(&name.name) {
            let shadowed = scope.frame.is_some_and(|f| f.args.iter().any(|a| a.0 == name.name));
            if !shadowed {
                return self.builtin(e, name, b, args, scope);
            }
        }
        let entry = self.names.get(&name.name).copied();
        let fi = match entry {
            Some((Entry::Fn(i), _)) => i,
            Some((Entry::Poisoned, _)) => return None,
            Some((other, _)) => {
                let d = Diagnostic::error(Kind::Name, format!("`{}` is {}, not a function", name.name, other.what()))
                    .at(name.span, "cannot be called");
                self.err(d);
                return None;
            }
            None => {
                let mut cands: Vec<String> =
                    self.names.iter().filter(|(_, (e, _))| matches!(e, Entry::Fn(_))).map(|(n, _)| n.clone()).collect();
                cands.extend(Builtin::ALL.iter().map(|(n, _)| n.to_string()));
                cands.sort();
                let mut d = Diagnostic::error(Kind::Name, format!("unknown function `{}`", name.name))
                    .at(name.span, "not declared");
                if let Some(s) = suggest::closest(&name.name, cands.iter().map(|s| s.as_str())) {
                    d = d.with_help(format!("did you mean `{s}`?"));
                }
                self.err(d);
                return None;
            }
        };
        let decl = self.fn_decls[fi];
        if decl.params.len() != args.len() {
            let d = Diagnostic::error(
                Kind::Arity,
                format!(
                    "`{}` takes {} argument{}, found {}",
                    name.name,
                    decl.params.len(),
                    plural(decl.params.len()),
                    args.len()
                ),
            )
            .at(e.span, format!("{} argument{}", args.len(), plural(args.len())))
            .with_label(decl.name.span, "declared here");
            self.err(d);
            return None;
        }
        let mut irs = Vec::new();
        let mut tys = Vec::new();
        for a in args {
            match self.expr(a, scope) {
                Some((ir, ty)) => {
                    irs.push(ir);
                    tys.push(Some(ty));
                }
                None => {
                    irs.push(Expr::Lit(Val::Scalar(0.0)));
                    tys.push(None);
                }
            }
        }
        if tys.iter().any(|t| t.is_none()) {
            return None;
        }
        let n_before = self.sink.diags.len();
        let ty = self.instantiate(fi, &tys, scope.ctx, e.span);
        if ty.is_none() && self.sink.diags.len() > n_before {
            // Point from the body's error back to this call.
            let last = self.sink.diags.len() - 1;
            let d = &mut self.sink.diags[last];
            let seen = d.secondary.iter().chain(d.primary.iter()).any(|l| l.span == e.span);
            if !seen {
                let desc: Vec<String> = tys.iter().flatten().map(|t| t.describe()).collect();
                d.secondary.push(crate::base::diagnostic::Label {
                    span: e.span,
                    message: format!("in this call of `{}` with {}", name.name, desc.join(", ")),
                });
            }
        }
        let ty = ty?;
        let constant = ty.constant && tys.iter().flatten().all(|t| t.constant);
        Some((Expr::Call(fi, irs), Ty { constant, ..ty }))
    }

    fn builtin(&mut self, e: &ast::Expr, name: &ast::Ident, b: Builtin, args: &[ast::Expr], scope: &Scope) -> Typed {
        if args.len() != b.arity() {
            let d = Diagnostic::error(
                Kind::Arity,
                format!("`{}` takes {} argument{}, found {}", b.name(), b.arity(), plural(b.arity()), args.len()),
            )
            .at(e.span, format!("{} argument{}", args.len(), plural(args.len())));
            self.err(d);
            return None;
        }
        if b == Builtin::Sigma {
            return self.sigma(e, &args[0], scope);
        }
        if b == Builtin::Der {
            return self.der(e, &args[0], scope);
        }
        let mut parts = Vec::new();
        for a in args {
            parts.push(self.expr(a, scope).map(|(i, t)| (i, t, a.span)));
        }
        let parts: Vec<(Expr, Ty, Span)> = parts.into_iter().collect::<Option<_>>()?;
        let constant = parts.iter().all(|p| p.1.constant);
        let fname = b.name();
        let argerr = |this: &mut Self, k: usize, want: &str| {
            let (_, t, s) = &parts[k];
            let d = Diagnostic::error(Kind::Shape, format!("`{fname}` expects {want}, found {}", t.describe()))
                .at(*s, format!("{}", t.shape))
                .with_label(name.span, format!("in this call of `{fname}`"));
            this.err(d);
            None
        };
        let uniterr = |this: &mut Self, k: usize, want: &str| {
            let (_, t, s) = &parts[k];
            let d = Diagnostic::error(Kind::Unit, format!("`{fname}` expects {want}, found a quantity in {}", t.dim))
                .at(*s, format!("in {}", t.dim));
            this.err(d);
            None
        };
        let t0 = parts[0].1;
        if t0.shape == Shape::Bool || parts.get(1).is_some_and(|p| p.1.shape == Shape::Bool) {
            let k = if t0.shape == Shape::Bool { 0 } else { 1 };
            return argerr(self, k, "a number");
        }
        let (shape, dim) = match b {
            Builtin::Sin
            | Builtin::Cos
            | Builtin::Tan
            | Builtin::Asin
            | Builtin::Acos
            | Builtin::Atan
            | Builtin::Exp
            | Builtin::Ln => {
                if !t0.dim.is_none() {
                    return uniterr(self, 0, "a dimensionless argument (angles are in rad)");
                }
                (t0.shape, Dim::NONE)
            }
            Builtin::Sqrt => match t0.dim.pow(0.5) {
                Some(d) => (t0.shape, d),
                None => return uniterr(self, 0, "a quantity whose unit has a square root"),
            },
            Builtin::Abs => (t0.shape, t0.dim),
            Builtin::Atan2 | Builtin::Min | Builtin::Max => {
                let t1 = parts[1].1;
                if t0.shape != t1.shape && t0.shape != Shape::Scalar && t1.shape != Shape::Scalar {
                    return argerr(self, 1, &format!("{}", t0.shape));
                }
                if !t0.fits(t1.dim) && !t1.fits(t0.dim) {
                    let d =
                        Diagnostic::error(Kind::Unit, format!("the arguments of `{fname}` must have the same unit"))
                            .at(parts[1].2, format!("in {}", t1.dim))
                            .with_label(parts[0].2, format!("in {}", t0.dim));
                    self.err(d);
                    return None;
                }
                let shape = if t0.shape == Shape::Scalar { t1.shape } else { t0.shape };
                (
                    shape,
                    if b == Builtin::Atan2 {
                        Dim::NONE
                    } else if t0.zero {
                        t1.dim
                    } else {
                        t0.dim
                    },
                )
            }
            Builtin::Norm => match t0.shape {
                Shape::Vector(_) => (Shape::Scalar, t0.dim),
                _ => return argerr(self, 0, "a vector"),
            },
            Builtin::Sum => match t0.shape {
                Shape::Vector(_) | Shape::Matrix(..) => (Shape::Scalar, t0.dim),
                _ => return argerr(self, 0, "a vector or a matrix"),
            },
            Builtin::Dot | Builtin::Cross => {
                let t1 = parts[1].1;
                let want = if b == Builtin::Cross { Some(3) } else { None };
                for (k, t) in [(0, t0), (1, t1)] {
                    match t.shape {
                        Shape::Vector(n) if want.is_none_or(|w| w == n) => {}
                        _ => return argerr(self, k, if b == Builtin::Cross { "two 3-vectors" } else { "two vectors" }),
                    }
                }
                if t0.shape != t1.shape {
                    return argerr(self, 1, &format!("{} like the first argument", t0.shape));
                }
                (if b == Builtin::Dot { Shape::Scalar } else { Shape::Vector(3) }, t0.dim.times(t1.dim))
            }
            Builtin::Inv | Builtin::Det => match t0.shape {
                Shape::Matrix(n, m) if n == m && n <= 3 => {
                    if b == Builtin::Inv {
                        (t0.shape, t0.dim.inv())
                    } else {
                        let mut d = Dim::NONE;
                        for _ in 0..n {
                            d = d.times(t0.dim);
                        }
                        (Shape::Scalar, d)
                    }
                }
                _ => return argerr(self, 0, "a square matrix of size 1 to 3"),
            },
            Builtin::Transpose => match t0.shape {
                Shape::Matrix(r, c) => (Shape::Matrix(c, r), t0.dim),
                _ => return argerr(self, 0, "a matrix"),
            },
            Builtin::Rx | Builtin::Ry | Builtin::Rz => {
                if t0.shape != Shape::Scalar {
                    return argerr(self, 0, "a scalar angle");
                }
                if !t0.dim.is_none() {
                    return uniterr(self, 0, "an angle");
                }
                (Shape::Matrix(3, 3), Dim::NONE)
            }
            Builtin::Rot => {
                if t0.shape != Shape::Vector(3) {
                    return argerr(self, 0, "a 3-vector axis");
                }
                let t1 = parts[1].1;
                if t1.shape != Shape::Scalar {
                    return argerr(self, 1, "a scalar angle");
                }
                if !t1.dim.is_none() {
                    return uniterr(self, 1, "an angle");
                }
                (Shape::Matrix(3, 3), Dim::NONE)
            }
            Builtin::Eye => {
                let ok = matches!(&parts[0].0, Expr::Lit(Val::Scalar(n)) if *n >= 1.0 && *n <= 64.0 && *n == n.round());
                if !ok || !t0.dim.is_none() {
                    return argerr(self, 0, "a constant whole number from 1 to 64");
                }
                let Expr::Lit(Val::Scalar(n)) = &parts[0].0 else { return None };
                (Shape::Matrix(*n as usize, *n as usize), Dim::NONE)
            }
            Builtin::Diag => match t0.shape {
                Shape::Vector(n) => (Shape::Matrix(n, n), t0.dim),
                Shape::Matrix(n, m) if n == m => (Shape::Vector(n), t0.dim),
                _ => return argerr(self, 0, "a vector or a square matrix"),
            },
            Builtin::Flatten => match t0.shape {
                Shape::Matrix(r, c) => (Shape::Vector(r * c), t0.dim),
                Shape::Vector(n) => (Shape::Vector(n), t0.dim),
                _ => return argerr(self, 0, "a matrix or a vector"),
            },
            Builtin::Reshape => {
                let Shape::Vector(n) = t0.shape else { return argerr(self, 0, "a vector") };
                let r = match &parts[1].0 {
                    Expr::Lit(Val::Scalar(r)) if parts[1].1.dim.is_none() && *r >= 1.0 && *r == r.round() => {
                        *r as usize
                    }
                    _ => return argerr(self, 1, "a constant whole number of rows"),
                };
                if n % r != 0 {
                    return argerr(self, 1, &format!("a number of rows that divides {n}"));
                }
                (Shape::Matrix(r, n / r), t0.dim)
            }
            Builtin::Skew => match t0.shape {
                Shape::Vector(3) => (Shape::Matrix(3, 3), t0.dim),
                _ => return argerr(self, 0, "a 3-vector"),
            },
            Builtin::Sigma | Builtin::Der => return None,
        };
        let irs = parts.into_iter().map(|p| p.0).collect();
        Some((Expr::Builtin(b, irs), Ty::new(shape, dim, constant)))
    }

    /// `der(c)`: the rate of control `c`, itself a control (created on first
    /// use, named `der(c)`, in the unit of `c` per second). It is zero in
    /// every stage (the stages see their controls hold still, or define
    /// them); a simulated recording moves the controls and gives it values.
    fn der(&mut self, e: &ast::Expr, arg: &ast::Expr, scope: &Scope) -> Typed {
        let (ir, _) = self.expr(arg, scope)?;
        let Expr::Input(Input::Control(c)) = ir else {
            let d = Diagnostic::error(Kind::Value, "`der(...)` takes a control").at(arg.span, "not a control");
            self.err(d);
            return None;
        };
        if self.controls[c].rate_of.is_some() {
            let d = Diagnostic::error(Kind::Value, "`der(der(...))`: only first derivatives of controls are known")
                .at(e.span, "a rate of a rate");
            self.err(d);
            return None;
        }
        let id = match self.controls.iter().position(|k| k.rate_of == Some(c)) {
            Some(id) => id,
            None => {
                let base = &self.controls[c];
                let unit = crate::base::units::Unit {
                    text: format!("{}/s", base.unit.text),
                    scale: base.unit.scale,
                    dim: base.dim.per(Dim::TIME),
                };
                let k = Control {
                    name: format!("der({})", base.name),
                    dim: unit.dim,
                    unit,
                    span: e.span,
                    rate_of: Some(c),
                };
                self.controls.push(k);
                self.controls.len() - 1
            }
        };
        let dim = self.controls[id].dim;
        Some((Expr::Input(Input::Control(id)), Ty::new(Shape::Scalar, dim, false)))
    }

    /// `sigma(p)`: the standard deviation of the current estimate of `p`.
    fn sigma(&mut self, e: &ast::Expr, arg: &ast::Expr, scope: &Scope) -> Typed {
        if !scope.sigma {
            let d = Diagnostic::error(
                Kind::Value,
                "`sigma(...)` can only be used in a `repeat` clause (`until` or `adjust`)",
            )
            .at(e.span, "no estimate here");
            self.err(d);
            return None;
        }
        let (ir, ty) = self.expr(arg, scope)?;
        let sig = |s: usize| Expr::Input(Input::Sigma(s));
        let out = match ir {
            Expr::Input(Input::Param(s)) => sig(s),
            Expr::Params { first, len: 1, scalar: true } => sig(first),
            Expr::Params { first, len, .. } => Expr::Vector((first..first + len).map(sig).collect()),
            _ => {
                let d =
                    Diagnostic::error(Kind::Value, "`sigma(...)` takes a parameter").at(arg.span, "not a parameter");
                self.err(d);
                return None;
            }
        };
        Some((out, Ty { constant: false, ..ty }))
    }

    fn index(&mut self, e: &ast::Expr, base: &ast::Expr, indices: &[ast::Expr], scope: &Scope) -> Typed {
        // Labelled groups and channels: `b[x]`, `theta0[2]`, `N[z]`.
        if let ExprKind::Name { qualifier, name } = &base.kind
            && let Some(r) = self.labelled(e, qualifier.as_ref(), name, indices, scope)
        {
            return r;
        }
        let (bir, bty) = self.expr(base, scope)?;
        let mut idx = Vec::new();
        for ix in indices {
            let (v, d, _) = self.const_expr(ix, &Scope::constant("an index"))?;
            match v {
                Val::Scalar(k) if d.is_none() && k == k.round() && k >= 1.0 => idx.push((k as usize - 1, ix.span)),
                _ => {
                    let d = Diagnostic::error(Kind::Value, "an index must be a whole number, counting from 1")
                        .at(ix.span, "not a valid index");
                    self.err(d);
                    return None;
                }
            }
        }
        let oob = |this: &mut Self, (k, span): (usize, Span), n: usize| {
            let d = Diagnostic::error(Kind::Shape, format!("index {} is out of range 1..{n}", k + 1))
                .at(span, "out of range")
                .with_label(base.span, format!("{}", bty.shape));
            this.err(d);
            None
        };
        let shape = match (bty.shape, idx.as_slice()) {
            (Shape::Vector(n), [i]) => {
                if i.0 >= n {
                    return oob(self, *i, n);
                }
                Shape::Scalar
            }
            (Shape::Matrix(r, c), [i, j]) => {
                if i.0 >= r {
                    return oob(self, *i, r);
                }
                if j.0 >= c {
                    return oob(self, *j, c);
                }
                Shape::Scalar
            }
            (Shape::Matrix(r, c), [i]) => {
                if i.0 >= r {
                    return oob(self, *i, r);
                }
                Shape::Vector(c)
            }
            (s, _) => {
                let d = Diagnostic::error(
                    Kind::Shape,
                    format!("{s} cannot be indexed with {} index{}", idx.len(), if idx.len() == 1 { "" } else { "es" }),
                )
                .at(e.span, "bad index");
                self.err(d);
                return None;
            }
        };
        let ir = Expr::Index(Box::new(bir), idx.into_iter().map(|i| i.0).collect());
        Some((ir, Ty { shape, ..bty }))
    }

    /// Label indexing of a parameter group or a channel. `None` when the
    /// base is not labelled (fall back to numeric indexing).
    fn labelled(
        &mut self,
        e: &ast::Expr,
        qualifier: Option<&ast::Ident>,
        name: &ast::Ident,
        indices: &[ast::Expr],
        scope: &Scope,
    ) -> Option<Typed> {
        let shadowed = scope
            .frame
            .is_some_and(|f| f.args.iter().any(|a| a.0 == name.name) || f.lets.iter().any(|a| a.0 == name.name))
            || scope.loop_vars.iter().any(|l| l.0 == name.name);
        if shadowed {
            return None;
        }
        enum Base {
            Group(usize),
            Channel(usize),
        }
        // `stage.p[label]` for a parameter local to that stage.
        let qualified_local = qualifier.and_then(|q| {
            let (idx, _) = self.stage_names.get(&q.name).copied()?;
            self.groups.iter().position(|g| g.name == name.name && g.stage == Some(idx))
        });
        let base = match scope.stage.and_then(|s| s.names.get(&name.name)) {
            _ if qualified_local.is_some() && self.global_group(&name.name).is_none() => {
                Base::Group(qualified_local.unwrap_or_default())
            }
            Some(Local::Param(g)) if qualifier.is_none() => Base::Group(*g),
            Some(_) if qualifier.is_none() => return None,
            _ => match self.names.get(&name.name).copied() {
                Some((Entry::Param(_), _)) => Base::Group(self.global_group(&name.name).map(Some).unwrap_or(None)?),
                Some((Entry::Channel(c), _)) if qualifier.is_none() => Base::Channel(c),
                Some((Entry::Poisoned, _)) => return Some(None),
                _ => return None,
            },
        };
        let (labels, owner) = match &base {
            Base::Group(g) => (self.groups[*g].labels.clone(), self.groups[*g].name.clone()),
            Base::Channel(c) => {
                (self.channels.get(*c).map(|ch| ch.labels.clone()).unwrap_or_default(), name.name.clone())
            }
        };
        if labels.is_empty() {
            return None;
        }
        if indices.len() != 1 {
            let d =
                Diagnostic::error(Kind::Shape, format!("`{owner}` takes one label")).at(e.span, "one label expected");
            self.err(d);
            return Some(None);
        }
        let label = match &indices[0].kind {
            ExprKind::Name { qualifier: None, name } => name.name.clone(),
            ExprKind::Number { value, unit: None } if *value == value.round() => format!("{}", *value as i64),
            _ => {
                let d = Diagnostic::error(Kind::Name, format!("`{owner}` is indexed by its labels"))
                    .at(indices[0].span, "not a label")
                    .with_note(format!("its labels are {}", labels.join(", ")));
                self.err(d);
                return Some(None);
            }
        };
        let Some(k) = labels.iter().position(|l| *l == label) else {
            let mut d = Diagnostic::error(Kind::Name, format!("`{owner}` has no element `{label}`"))
                .at(indices[0].span, "unknown label")
                .with_note(format!("its labels are {}", labels.join(", ")));
            if let Some(s) = suggest::closest(&label, labels.iter().map(|s| s.as_str())) {
                d = d.with_help(format!("did you mean `{owner}[{s}]`?"));
            }
            self.err(d);
            return Some(None);
        };
        let r = match base {
            Base::Group(g) => {
                let grp = &self.groups[g];
                let slot = grp.first + k;
                let dim = grp.dim;
                if let Some(q) = qualifier {
                    // Re-check the qualifier through the estimate path.
                    let (ir, ty) = match self.estimate_ref(q, name, scope) {
                        Some(x) => x,
                        None => return Some(None),
                    };
                    let Expr::Estimates { stage, .. } = ir else { return Some(None) };
                    Some((Expr::Input(Input::Estimate(stage, slot)), Ty::new(Shape::Scalar, ty.dim, false)))
                } else {
                    if scope.ctx == Ctx::Const {
                        self.not_allowed(name, scope, "parameters");
                        return Some(None);
                    }
                    Some((Expr::Input(Input::Param(slot)), Ty::new(Shape::Scalar, dim, false)))
                }
            }
            Base::Channel(c) => {
                if scope.ctx != Ctx::Stage {
                    let d = Diagnostic::error(
                        Kind::Name,
                        format!("measured data `{}` can only be used inside a stage", name.name),
                    )
                    .at(name.span, format!("not available in {}", scope.what));
                    self.err(d);
                    return Some(None);
                }
                let dim = self.channel_type(c).map(|t| t.dim);
                dim.map(|dim| (Expr::Input(Input::Channel(c, k)), Ty::new(Shape::Scalar, dim, false)))
            }
        };
        Some(r)
    }

    /// Checks an expression has the given dimension (and any shape).
    pub(super) fn expect_dim(&mut self, span: Span, ty: &Ty, dim: Dim, what: &str) -> bool {
        if !ty.fits(dim) {
            self.err(unit_mismatch(span, what, dim, ty.dim));
            return false;
        }
        true
    }
}

pub(super) fn shape_of(v: &Val<f64>) -> Shape {
    match v {
        Val::Scalar(_) => Shape::Scalar,
        Val::Vector(x) => Shape::Vector(x.len()),
        Val::Matrix { rows, cols, .. } => Shape::Matrix(*rows, *cols),
    }
}

fn plural(n: usize) -> &'static str {
    if n == 1 { "" } else { "s" }
}

/// Whether `name` multiplies `e`: `e` is `name`, or a product (or the
/// numerator of a quotient) with `name` as a factor, so that a unit on
/// `name` is a unit on `e`.
fn is_factor(e: &ast::Expr, name: &str) -> bool {
    match &e.kind {
        ExprKind::Name { qualifier: None, name: n } => n.name == name,
        ExprKind::Paren(x) | ExprKind::Unary { op: UnOp::Neg, expr: x } => is_factor(x, name),
        ExprKind::Binary { op: BinOp::Mul | BinOp::ElemMul, lhs, rhs, .. } => {
            is_factor(lhs, name) || is_factor(rhs, name)
        }
        ExprKind::Binary { op: BinOp::Div | BinOp::ElemDiv, lhs, .. } => is_factor(lhs, name),
        _ => false,
    }
}
