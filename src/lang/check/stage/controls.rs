//! `control c = EXPR` in a stage, and the order of such definitions.

use super::super::types::Shape;
use super::*;
use crate::lang::ir::{Input, shared};

impl Checker<'_> {
    pub(super) fn stage_controls(&mut self, dr: &mut Draft, defs: &[(ast::Ident, ast::Expr)]) {
        for (name, value) in defs {
            let Some(c) = self.control_named(name) else { continue };
            if dr.columns.contains(&c) {
                let d =
                    Diagnostic::error(Kind::Stage, format!("control `{}` is already set by the schedule", name.name))
                        .at(name.span, "set twice");
                self.err(d);
                continue;
            }
            if dr.controls_set.contains(&c) {
                let d = Diagnostic::error(Kind::Stage, format!("control `{}` is set twice", name.name))
                    .at(name.span, "set again");
                self.err(d);
                continue;
            }
            let scope = self.stage_scope(&dr.sc, false, "a control value");
            let Some((ir, ty)) = self.expr(value, &scope) else { continue };
            if ty.shape != Shape::Scalar {
                let d = Diagnostic::error(Kind::Shape, format!("a control is a scalar, found {}", ty.shape))
                    .at(value.span, "not a scalar");
                self.err(d);
                continue;
            }
            let dim = self.controls[c].dim;
            if !self.expect_dim(value.span, &ty, dim, &format!("control `{}`", name.name)) {
                continue;
            }
            dr.controls_set.push(c);
            dr.control_spans.push((c, value.span));
            dr.st.controls.push((c, ir));
        }
    }

    /// Controls defined in terms of other stage controls: inline the
    /// earlier definitions (a later one would be used before it is set).
    /// Each definition becomes one shared node, so that `c2 = c1 + c1`
    /// holds `c1` once, not twice: a chain of definitions stays as large as
    /// its text. Each one is then measured as the DAG it is.
    pub(super) fn expand_controls(&mut self, s: &ast::StageDecl, dr: &mut Draft) {
        let mut expanded: Vec<(usize, Expr)> = Vec::new();
        for (c, e) in &dr.st.controls {
            let mut later = None;
            e.visit_inputs(self.env(), &mut |i| {
                if let Input::Control(k) = i
                    && !expanded.iter().any(|(x, _)| *x == k)
                    && dr.st.controls.iter().any(|(x, _)| *x == k)
                {
                    later = Some(k);
                }
            });
            if let Some(k) = later {
                let d = Diagnostic::error(
                    Kind::Stage,
                    format!("control `{}` is used before this stage sets it", self.controls[k].name),
                )
                .at(s.name.span, format!("in the definition of `{}`", self.controls[*c].name))
                .with_help("set controls in the order they depend on each other");
                self.err(d);
            }
            let e2 = shared(e.substitute(&|i| match i {
                Input::Control(k) => expanded.iter().find(|(x, _)| *x == k).map(|(_, d)| d.clone()),
                _ => None,
            }));
            let span = dr.control_spans.iter().find(|(x, _)| x == c).map(|(_, s)| *s).unwrap_or(s.name.span);
            self.check_size(&e2, span);
            expanded.push((*c, e2));
        }
        dr.st.controls = expanded;
    }

    pub(super) fn control_named(&mut self, name: &ast::Ident) -> Option<usize> {
        match self.names.get(&name.name).copied() {
            Some((Entry::Control(c), _)) => Some(c),
            Some((Entry::Poisoned, _)) => None,
            Some((e, _)) => {
                let d = Diagnostic::error(Kind::Name, format!("`{}` is {}, not a control", name.name, e.what()))
                    .at(name.span, "not a control");
                self.err(d);
                None
            }
            None => {
                let cands: Vec<String> = self.controls.iter().map(|c| c.name.clone()).collect();
                let mut d = Diagnostic::error(Kind::Name, format!("unknown control `{}`", name.name))
                    .at(name.span, "not declared");
                if let Some(c) = suggest::closest(&name.name, cands.iter().map(|s| s.as_str())) {
                    d = d.with_help(format!("did you mean `{c}`?"));
                }
                self.err(d);
                None
            }
        }
    }
}
