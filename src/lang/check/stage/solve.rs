//! The `solve` line and its settings, and `subject to` constraints.

use super::super::types::Shape;
use super::*;
use crate::base::settings::{self, SolverKind, SolverSpec};
use crate::lang::ir::BinOp as IBin;

impl Checker<'_> {
    pub(super) fn stage_solve(&mut self, dr: &mut Draft, solver: &ast::Ident, settings: &[ast::Setting], span: &Span) {
        if let Some(first) = dr.solve_seen {
            let d = Diagnostic::error(Kind::Stage, "a stage has one `solve` line")
                .at(*span, "second")
                .with_label(first, "first");
            self.err(d);
            return;
        }
        dr.solve_seen = Some(*span);
        if let Some(spec) = self.solver(solver, settings) {
            dr.st.solver = spec;
        }
    }

    pub(super) fn stage_constraint(&mut self, dr: &mut Draft, e: &ast::Expr, span: &Span) {
        if let Some(c) = self.constraint(&dr.sc, e, *span) {
            dr.st.constraints.push(c);
        }
    }

    /// Only `qp` enforces `subject to` constraints.
    pub(super) fn constraints_need_qp(&mut self, dr: &Draft) {
        if let (Some(c), false) = (dr.st.constraints.first(), dr.st.solver.kind() == SolverKind::Qp) {
            let d = Diagnostic::error(Kind::Stage, "`subject to` constraints need `solve qp`")
                .at(c.span, "a constraint")
                .with_note(format!(
                    "this stage solves with `{}`, which does not enforce constraints",
                    dr.st.solver.kind().name()
                ));
            self.err(d);
        }
    }

    fn constraint(&mut self, sc: &StageScope, e: &ast::Expr, span: Span) -> Option<Constraint> {
        let ast::ExprKind::Binary { op, lhs, rhs, .. } = &e.kind else {
            let d = Diagnostic::error(Kind::Stage, "`subject to` needs a comparison: `a <= b`, `a >= b` or `a == b`")
                .at(e.span, "not a comparison");
            self.err(d);
            return None;
        };
        let kind = match op {
            ast::BinOp::Le | ast::BinOp::Lt => (ConstraintKind::Le, false),
            ast::BinOp::Ge | ast::BinOp::Gt => (ConstraintKind::Le, true),
            ast::BinOp::Eq => (ConstraintKind::Eq, false),
            _ => {
                let d = Diagnostic::error(Kind::Stage, "`subject to` needs `<=`, `>=` or `==`")
                    .at(e.span, "not a constraint");
                self.err(d);
                return None;
            }
        };
        let scope = self.stage_scope(sc, false, "a constraint");
        let l = self.expr(lhs, &scope);
        let r = self.expr(rhs, &scope);
        let ((li, lt), (ri, rt)) = (l?, r?);
        if lt.shape != Shape::Scalar || rt.shape != Shape::Scalar {
            let d = Diagnostic::error(Kind::Shape, "a constraint compares scalars").at(e.span, "not scalar");
            self.err(d);
            return None;
        }
        if !lt.fits(rt.dim) && !rt.fits(lt.dim) {
            let d = Diagnostic::error(
                Kind::Unit,
                format!("cannot compare a quantity in {} with one in {}", lt.dim, rt.dim),
            )
            .at(e.span, "units differ");
            self.err(d);
            return None;
        }
        let expr = if kind.1 {
            Expr::Binary(IBin::Sub, Box::new(ri), Box::new(li))
        } else {
            Expr::Binary(IBin::Sub, Box::new(li), Box::new(ri))
        };
        Some(Constraint { expr, kind: kind.0, span })
    }

    fn solver(&mut self, solver: &ast::Ident, settings: &[ast::Setting]) -> Option<SolverSpec> {
        let Some(kind) = SolverKind::lookup(&solver.name) else {
            let names = SolverKind::ALL.map(|(n, _)| n);
            let mut d = Diagnostic::error(Kind::Stage, format!("unknown solver `{}`", solver.name))
                .at(solver.span, "not a solver")
                .with_note(format!("solvers: {}", names.join(", ")));
            if let Some(s) = suggest::closest(&solver.name, names) {
                d = d.with_help(format!("did you mean `{s}`?"));
            }
            self.err(d);
            return None;
        };
        let specs = kind.settings();
        let mut values = settings::defaults(specs);
        let mut seen: Vec<&str> = Vec::new();
        for s in settings {
            let Some(i) = specs.iter().position(|x| x.name == s.name.name) else {
                let names: Vec<&str> = specs.iter().map(|x| x.name).collect();
                let mut d =
                    Diagnostic::error(Kind::Stage, format!("`{}` has no setting `{}`", kind.name(), s.name.name))
                        .at(s.name.span, "unknown setting")
                        .with_note(format!("settings of `{}`: {}", kind.name(), names.join(", ")));
                if let Some(c) = suggest::closest(&s.name.name, names) {
                    d = d.with_help(format!("did you mean `{c}`?"));
                }
                self.err(d);
                continue;
            };
            if seen.contains(&specs[i].name) {
                let d = Diagnostic::error(Kind::Stage, format!("setting `{}` is given twice", s.name.name))
                    .at(s.name.span, "again");
                self.err(d);
                continue;
            }
            seen.push(specs[i].name);
            let Some(v) = self.const_scalar(&s.value, Dim::NONE, "a solver setting") else { continue };
            if let Err(msg) = specs[i].validate(v) {
                let d = Diagnostic::error(Kind::Value, msg.clone())
                    .at(s.value.span, format!("{v}"))
                    .with_note(specs[i].doc.to_string());
                self.err(d);
                continue;
            }
            values[i] = v;
        }
        Some(SolverSpec::from_values(kind, &values))
    }
}
