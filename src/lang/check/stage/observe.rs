//! `observe` lines: a channel's model against its data, or two
//! expressions; their sigmas; `sigma auto`.

use super::super::types::{Shape, Ty};
use super::*;
use crate::lang::ir::{BinOp as IBin, Input};

impl Checker<'_> {
    #[allow(clippy::too_many_arguments)]
    pub(super) fn stage_observe(
        &mut self,
        dr: &mut Draft,
        name: &Option<ast::Ident>,
        lhs: &ast::Expr,
        rhs: &Option<ast::Expr>,
        sigma: &Option<ast::Expr>,
        sigma_auto: &Option<Span>,
        span: &Span,
    ) {
        let k = dr.st.observations.len() + 1;
        let oname = name.as_ref().map(|n| n.name.clone());
        let other = if sigma_auto.is_some() { dr.first_plain } else { dr.first_auto };
        if let Some(first) = other {
            let (here, there) = if sigma_auto.is_some() {
                ("auto here", "declared noise here")
            } else {
                ("declared noise here", "auto here")
            };
            let d = Diagnostic::error(Kind::Stage, "`sigma auto` applies to every observation of a stage or to none")
                .at(*span, here)
                .with_label(first, there)
                .with_note("the residual scatter scales one covariance: a stage cannot mix it with declared noise");
            self.err(d);
        }
        match sigma_auto {
            Some(_) => dr.first_auto = dr.first_auto.or(Some(*span)),
            None => dr.first_plain = dr.first_plain.or(Some(*span)),
        }
        dr.st.sigma_auto |= sigma_auto.is_some();
        match self.observation(&dr.sc, oname, k, lhs, rhs.as_ref(), sigma.as_ref(), *span) {
            Some(mut o) => {
                if sigma_auto.is_some() {
                    o.sigma = Some(Expr::Lit(Val::Scalar(1.0)));
                }
                dr.st.observations.push(o)
            }
            None => dr.obs_failed = true,
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn observation(
        &mut self,
        sc: &StageScope,
        name: Option<String>,
        k: usize,
        lhs: &ast::Expr,
        rhs: Option<&ast::Expr>,
        sigma: Option<&ast::Expr>,
        span: Span,
    ) -> Option<Observation> {
        let scope = self.stage_scope(sc, false, "an observation");
        // `observe N`: the channel's model minus its data.
        if rhs.is_none()
            && let ast::ExprKind::Name { qualifier: None, name: n } = &lhs.kind
            && let Some((Entry::Channel(c), _)) = self.names.get(&n.name).copied()
            && !sc.names.contains_key(&n.name)
        {
            let ty = self.channel_type(c)?;
            let ch = &self.channels[c];
            let Some(model) = ch.model.clone() else {
                let d = Diagnostic::error(Kind::Stage, format!("`observe {}` needs a model of `{}`", n.name, n.name))
                    .at(lhs.span, "a channel known only from data")
                    .with_label(ch.span, "declared without `= MODEL`")
                    .with_help(format!("observe an expression of the data: `observe f({}) ~ expected`", n.name));
                self.err(d);
                return None;
            };
            let data = Expr::Channel { id: c, len: ch.len(), scalar: ch.labels.is_empty() };
            let residual = Expr::Binary(IBin::Sub, Box::new(model), Box::new(data));
            let sig = self.obs_sigma(sc, sigma, &ty)?;
            return Some(Observation {
                name: name.unwrap_or_else(|| n.name.clone()),
                residual,
                len: ty.shape.n_elems(),
                dim: ty.dim,
                sigma: sig,
                channel: Some(c),
                span,
            });
        }
        let l = self.expr(lhs, &scope);
        let r = rhs.map(|r| self.expr(r, &scope));
        let (li, lt) = l?;
        let (residual, ty) = match r {
            None => (li, lt),
            Some(r) => {
                let (ri, rt) = r?;
                let rspan = rhs.map(|r| r.span).unwrap_or(span);
                if lt.shape != rt.shape {
                    let d = Diagnostic::error(
                        Kind::Shape,
                        format!("the two sides of `~` differ: {} and {}", lt.shape, rt.shape),
                    )
                    .at(rspan, format!("{}", rt.shape))
                    .with_label(lhs.span, format!("{}", lt.shape));
                    self.err(d);
                    return None;
                }
                if !lt.fits(rt.dim) && !rt.fits(lt.dim) {
                    let d = Diagnostic::error(
                        Kind::Unit,
                        format!("the two sides of `~` differ in unit: {} and {}", lt.dim, rt.dim),
                    )
                    .at(rspan, format!("in {}", rt.dim))
                    .with_label(lhs.span, format!("in {}", lt.dim));
                    self.err(d);
                    return None;
                }
                let mut ty = if lt.zero { rt } else { lt };
                ty.constant = lt.constant && rt.constant;
                (Expr::Binary(IBin::Sub, Box::new(li), Box::new(ri)), ty)
            }
        };
        match ty.shape {
            Shape::Scalar | Shape::Vector(_) => {}
            s => {
                let d = Diagnostic::error(Kind::Shape, format!("an observation is a scalar or a vector, found {s}"))
                    .at(lhs.span, format!("{s}"));
                self.err(d);
                return None;
            }
        }
        if ty.constant {
            let d = Diagnostic::error(Kind::Stage, "this observation does not depend on anything")
                .at(lhs.span, "constant")
                .with_note("an observation must involve parameters and usually data");
            self.err(d);
            return None;
        }
        let mut reads_param = false;
        let aggs = &self.aggregates;
        residual.visit_inputs(self.env(), &mut |i| {
            reads_param |= match i {
                Input::Param(_) | Input::Estimate(..) => true,
                Input::Aggregate(a, _) => aggs.get(a).is_some_and(|a| a.reads_params),
                _ => false,
            }
        });
        if !reads_param {
            let d = Diagnostic::error(Kind::Stage, "this observation does not involve any parameter")
                .at(lhs.span, "no parameter")
                .with_help(
                    "`observe N` compares a channel's model with its data; `observe A ~ B` compares two expressions",
                );
            self.err(d);
            return None;
        }
        let sig = self.obs_sigma(sc, sigma, &ty)?;
        Some(Observation {
            name: name.unwrap_or_else(|| format!("obs{k}")),
            residual,
            len: ty.shape.n_elems(),
            dim: ty.dim,
            sigma: sig,
            channel: None,
            span,
        })
    }

    fn obs_sigma(&mut self, sc: &StageScope, sigma: Option<&ast::Expr>, ty: &Ty) -> Option<Option<Expr>> {
        let Some(e) = sigma else { return Some(None) };
        let scope = self.stage_scope(sc, false, "an observation's sigma");
        let (ir, st) = self.expr(e, &scope)?;
        if st.shape != Shape::Scalar && st.shape != ty.shape {
            let d =
                Diagnostic::error(Kind::Shape, format!("sigma must be a scalar or {}, found {}", ty.shape, st.shape))
                    .at(e.span, "wrong shape");
            self.err(d);
            return None;
        }
        if !self.expect_dim(e.span, &st, ty.dim, "the observation's sigma") {
            return None;
        }
        Some(Some(ir))
    }
}
