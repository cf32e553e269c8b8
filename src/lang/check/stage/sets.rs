//! `set p = EXPR`: closed-form stages.

use super::super::types::Shape;
use super::*;
use crate::lang::ir::Input;

impl Checker<'_> {
    pub(super) fn stage_set(&mut self, dr: &mut Draft, target: &ast::ParamRef, value: &ast::Expr, span: &Span) {
        let Some(slots) = self.param_ref_slots(target, Some(&dr.sc)) else { return };
        if dr.st.sets.iter().any(|(s, _)| s.iter().any(|x| slots.contains(x))) {
            let d = Diagnostic::error(Kind::Stage, "a parameter is set twice in this stage").at(*span, "again");
            self.err(d);
            return;
        }
        let scope = Scope {
            agg: if dr.sc.intervals.is_some() { AggMode::Samples } else { AggMode::No },
            ..self.stage_scope(&dr.sc, false, "a `set` value")
        };
        let Some((ir, ty)) = self.expr(value, &scope) else { return };
        let g = self.slots[slots[0]].group;
        let whole = target.labels.is_empty() && !self.groups[g].labels.is_empty();
        let want = if whole { Shape::Vector(slots.len()) } else { Shape::Scalar };
        let want = if slots.len() > 1 && !whole { Shape::Vector(slots.len()) } else { want };
        if ty.shape != want {
            let d = Diagnostic::error(
                Kind::Shape,
                format!(
                    "`set {}` needs {want}, found {}",
                    self.slots[slots[0]].name.split('[').next().unwrap_or(""),
                    ty.shape
                ),
            )
            .at(value.span, format!("{}", ty.shape))
            .with_help("`vec(M)` lists a matrix's elements row by row");
            self.err(d);
            return;
        }
        let dim = self.groups[g].dim;
        if !self.expect_dim(value.span, &ty, dim, "the value") {
            return;
        }
        let mut bad = false;
        ir.visit_inputs(self.env(), &mut |i| bad |= matches!(i, Input::Channel(..) | Input::Control(_) | Input::Time));
        if bad {
            let d = Diagnostic::error(Kind::Stage, "a `set` value reads recorded data through aggregates only")
                .at(value.span, "reads a sample, a control or the time")
                .with_help("aggregate the data: `mean(acc in x_p)`");
            self.err(d);
            return;
        }
        dr.st.sets.push((slots, ir));
    }

    /// A closed-form stage: its `set` lines are the whole method.
    pub(super) fn closed_form_alone(&mut self, s: &ast::StageDecl, dr: &Draft) {
        let mixed = [
            (!dr.st.observations.is_empty(), "`observe`"),
            (!dr.st.estimate.is_empty(), "`estimate`"),
            (dr.solve_seen.is_some(), "`solve`"),
            (dr.st.repeat.is_some(), "`repeat`"),
        ];
        for (present, what) in mixed {
            if present {
                let d = Diagnostic::error(Kind::Stage, format!("a stage with `set` lines cannot also have {what}"))
                    .at(s.name.span, "closed-form stage")
                    .with_note(
                        "`set` computes estimates in closed form; observations need a solver stage of their own",
                    );
                self.err(d);
            }
        }
    }
}
