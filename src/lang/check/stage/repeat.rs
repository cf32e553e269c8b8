//! `repeat at most N until COND { adjust c by EXPR }`: re-execution of a
//! calibration with physical controls moved.

use super::super::types::Shape;
use super::*;
use crate::lang::ir::Input;

impl Checker<'_> {
    pub(super) fn stage_repeat(
        &mut self,
        dr: &mut Draft,
        max: &u64,
        max_span: &Span,
        until: &ast::Expr,
        adjust: &[(ast::Ident, ast::Expr)],
        span: &Span,
    ) {
        if dr.st.repeat.is_some() {
            let d = Diagnostic::error(Kind::Stage, "a stage has at most one `repeat` clause").at(*span, "second");
            self.err(d);
            return;
        }
        if *max < 1 || *max > 1000 {
            let d = Diagnostic::error(Kind::Value, "a repeat count must be between 1 and 1000")
                .at(*max_span, "out of range");
            self.err(d);
            return;
        }
        let scope = self.stage_scope(&dr.sc, true, "an iterate-until condition");
        let cond = self.expr(until, &scope);
        if let Some((ir, _)) = &cond
            && !self.reads_only_estimates(ir, until.span, "an `until` condition")
        {
            return;
        }
        if let Some((_, ty)) = &cond
            && ty.shape != Shape::Bool
        {
            let d = Diagnostic::error(Kind::Shape, format!("`until` needs a condition, found {}", ty.shape))
                .at(until.span, "not a condition")
                .with_help("compare, e.g. `abs(x) < 0.1 arcsec`");
            self.err(d);
            return;
        }
        let mut adj: Vec<(usize, Expr)> = Vec::new();
        for (c, amount) in adjust {
            let Some(ci) = self.control_named(c) else { continue };
            if dr.source_failed {
                continue;
            }
            if adj.iter().any(|(k, _)| *k == ci) {
                let d = Diagnostic::error(Kind::Stage, format!("`{}` is adjusted twice", c.name)).at(c.span, "again");
                self.err(d);
                continue;
            }
            if !dr.columns.contains(&ci) {
                let d = Diagnostic::error(
                    Kind::Stage,
                    format!("`adjust` needs a schedule column, and `{}` is not one here", c.name),
                )
                .at(c.span, "not a column of this stage's schedule");
                self.err(d);
                continue;
            }
            let scope = self.stage_scope(&dr.sc, true, "an adjustment");
            let Some((ir, ty)) = self.expr(amount, &scope) else { continue };
            if !self.reads_only_estimates(&ir, amount.span, "an adjustment") {
                continue;
            }
            if ty.shape != Shape::Scalar {
                let d = Diagnostic::error(Kind::Shape, format!("an adjustment is a scalar, found {}", ty.shape))
                    .at(amount.span, "not a scalar");
                self.err(d);
                continue;
            }
            let dim = self.controls[ci].dim;
            if self.expect_dim(amount.span, &ty, dim, &format!("an adjustment of `{}`", c.name)) {
                adj.push((ci, ir));
            }
        }
        if let Some((ir, _)) = cond {
            dr.st.repeat = Some(Repeat { max: *max, until: ir, adjust: adj });
        }
    }

    /// `until` and `adjust` are evaluated once per pass, after the solve:
    /// they may read estimates and sigmas, not data, controls or the time.
    fn reads_only_estimates(&mut self, ir: &Expr, span: Span, what: &str) -> bool {
        let mut data = false;
        ir.visit_inputs(self.env(), &mut |i| data |= matches!(i, Input::Channel(..) | Input::Control(_) | Input::Time));
        if data {
            let d = Diagnostic::error(Kind::Stage, format!("{what} may only read estimates"))
                .at(span, "reads data, a control or the time")
                .with_note("it is evaluated once per pass, after the solve");
            self.err(d);
        }
        !data
    }
}
