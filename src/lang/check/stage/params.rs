//! Which parameters a stage estimates, holds fixed or takes a prior on,
//! and its gauge.

use super::*;

impl Checker<'_> {
    pub(super) fn stage_estimate(&mut self, dr: &mut Draft, refs: &[ast::ParamRef]) {
        for r in refs {
            let Some(slots) = self.param_ref_slots(r, Some(&dr.sc)) else { continue };
            let g = self.slots[slots[0]].group;
            if self.groups[g].fixed {
                let d = Diagnostic::error(
                    Kind::Stage,
                    format!("`{}` is declared `fixed` and cannot be estimated", self.groups[g].name),
                )
                .at(r.span, "fixed parameter")
                .with_label(self.groups[g].span, "declared here");
                self.err(d);
                continue;
            }
            for sl in slots {
                if let Some((_, first)) = dr.estimated.iter().find(|(e, _)| *e == sl) {
                    let d = Diagnostic::error(Kind::Stage, format!("`{}` is estimated twice", self.slots[sl].name))
                        .at(r.span, "again")
                        .with_label(*first, "first here");
                    self.err(d);
                    continue;
                }
                dr.estimated.push((sl, r.span));
            }
        }
    }

    pub(super) fn stage_fix(&mut self, dr: &mut Draft, items: &[(ast::ParamRef, Option<ast::Expr>)]) {
        for (r, value) in items {
            let Some(slots) = self.param_ref_slots(r, Some(&dr.sc)) else { continue };
            let vals = match value {
                Some(v) => {
                    let g = self.slots[slots[0]].group;
                    let dim = self.groups[g].dim;
                    let Some((val, d, t)) = self.const_expr(v, &Scope::constant("a fixed value")) else {
                        continue;
                    };
                    if !t.fits(dim) {
                        self.err(super::super::decls::unit_mismatch(v.span, "the fixed value", dim, d));
                        continue;
                    }
                    let Some(vs) = self.per_element(&val, slots.len(), v.span, "fixed value", slots.len() > 1) else {
                        continue;
                    };
                    vs.into_iter().map(Some).collect()
                }
                None => vec![None; slots.len()],
            };
            for (sl, v) in slots.into_iter().zip(vals) {
                dr.fixed.push((sl, r.span));
                dr.st.fixes.push((sl, v));
            }
        }
    }

    pub(super) fn stage_gauge(&mut self, dr: &mut Draft, kind: &ast::Ident, params: &[ast::ParamRef]) {
        if kind.name != "min_norm" {
            let d = Diagnostic::error(Kind::Stage, format!("unknown gauge `{}`", kind.name))
                .at(kind.span, "expected `min_norm`")
                .with_note("or hold a parameter with `fix` to choose the gauge yourself");
            self.err(d);
            return;
        }
        let mut slots = Vec::new();
        for r in params {
            if let Some(sl) = self.param_ref_slots(r, Some(&dr.sc)) {
                slots.extend(sl);
            }
        }
        dr.st.gauges.push(Gauge { kind: GaugeKind::MinNorm, slots });
    }

    pub(super) fn stage_prior_from(&mut self, dr: &mut Draft, stages: &[ast::Ident], params: &[ast::ParamRef]) {
        for f in stages {
            if let Some(i) = self.earlier_stage(&dr.sc, f) {
                dr.st.prior_from.push(i);
            }
        }
        for r in params {
            if let Some(sl) = self.param_ref_slots(r, Some(&dr.sc)) {
                dr.st.prior_slots.extend(sl);
            }
        }
    }

    /// `consider p, q prior S, ...`: the slots, each once, with the declared
    /// standard deviations where given.
    pub(super) fn stage_consider(&mut self, dr: &mut Draft, items: &[(ast::ParamRef, Option<ast::Expr>)], span: Span) {
        for (r, prior) in items {
            let Some(slots) = self.param_ref_slots(r, Some(&dr.sc)) else { continue };
            let sigmas = match prior {
                Some(p) => {
                    let dim = self.groups[self.slots[slots[0]].group].dim;
                    let what = "the standard deviation of a considered parameter";
                    let Some((val, d, t)) = self.const_expr(p, &Scope::constant(what)) else { continue };
                    if !t.fits(dim) {
                        self.err(super::super::decls::unit_mismatch(p.span, what, dim, d));
                        continue;
                    }
                    let Some(vs) = self.per_element(&val, slots.len(), p.span, "prior", slots.len() > 1) else {
                        continue;
                    };
                    if vs.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
                        let d = Diagnostic::error(Kind::Value, "a prior standard deviation must be positive")
                            .at(p.span, "not positive");
                        self.err(d);
                        continue;
                    }
                    vs.into_iter().map(Some).collect()
                }
                None => vec![None; slots.len()],
            };
            for (s, sg) in slots.into_iter().zip(sigmas) {
                if !dr.st.consider.contains(&s) {
                    dr.st.consider.push(s);
                    dr.st.consider_sigma.push(sg);
                }
            }
        }
        dr.consider_span = Some(span);
    }

    /// A parameter is estimated or fixed, not both; the estimated ones in
    /// declaration order become the stage's unknowns.
    pub(super) fn settle_estimates(&mut self, dr: &mut Draft) {
        for (sl, span) in &dr.fixed {
            if let Some((_, es)) = dr.estimated.iter().find(|(e, _)| e == sl) {
                let d =
                    Diagnostic::error(Kind::Stage, format!("`{}` is both estimated and fixed", self.slots[*sl].name))
                        .at(*span, "fixed here")
                        .with_label(*es, "estimated here");
                self.err(d);
            }
        }
        dr.st.estimate = dr.estimated.iter().map(|e| e.0).collect();
        if let Some(span) = dr.consider_span
            && let Some(s) = dr.st.consider.iter().find(|s| dr.st.estimate.contains(s))
        {
            let d =
                Diagnostic::error(Kind::Stage, format!("`{}` is both estimated and considered", self.slots[*s].name))
                    .at(span, "considered here: held at its value, its uncertainty carried")
                    .with_help("estimate it, or consider it, not both");
            self.err(d);
        }
    }

    /// A gauge covers estimated parameters only.
    pub(super) fn gauges_estimated(&mut self, s: &ast::StageDecl, dr: &Draft) {
        for g in &dr.st.gauges {
            for sl in &g.slots {
                if !dr.st.estimate.contains(sl) {
                    let d = Diagnostic::error(
                        Kind::Stage,
                        format!("the gauge names `{}`, which this stage does not estimate", self.slots[*sl].name),
                    )
                    .at(s.name.span, "in this stage");
                    self.err(d);
                }
            }
        }
    }
}
