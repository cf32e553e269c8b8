//! Rotation schedules: tables of control values, with "unchanged" marks,
//! per-row dwell times and `for` generators, expanded to plain rows.

use super::types::Shape;
use super::*;

impl<'a> Checker<'a> {
    pub(super) fn schedule(&mut self, s: &ast::ScheduleDecl) -> Option<Schedule> {
        let mut columns = Vec::new();
        let mut ok = true;
        for c in &s.columns {
            match self.names.get(&c.name).copied() {
                Some((Entry::Control(i), _)) => {
                    if columns.contains(&i) {
                        let d = Diagnostic::error(Kind::Schedule, format!("column `{}` appears twice", c.name))
                            .at(c.span, "repeated");
                        self.err(d);
                        ok = false;
                    }
                    columns.push(i);
                }
                Some((Entry::Poisoned, _)) => ok = false,
                Some((e, _)) => {
                    let d = Diagnostic::error(
                        Kind::Schedule,
                        format!("schedule column `{}` is {}, not a control", c.name, e.what()),
                    )
                    .at(c.span, "not a control")
                    .with_help(format!("declare it with `control {} : rad`", c.name));
                    self.err(d);
                    ok = false;
                }
                None => {
                    let cands: Vec<String> = self.controls.iter().map(|c| c.name.clone()).collect();
                    let mut d = Diagnostic::error(Kind::Schedule, format!("unknown control `{}`", c.name))
                        .at(c.span, "not declared");
                    d = match suggest::closest(&c.name, cands.iter().map(|s| s.as_str())) {
                        Some(x) => {
                            d.with_help(format!("did you mean `{x}`? (or declare it with `control {} : rad`)", c.name))
                        }
                        None => d.with_help(format!("declare it with `control {} : rad`", c.name)),
                    };
                    self.err(d);
                    ok = false;
                }
            }
        }
        let unit = match &s.unit {
            Some(u) => {
                let (v, dim, _) = self.const_expr(u, &Scope::constant("a schedule unit"))?;
                match v {
                    Val::Scalar(x) => Some((x, dim)),
                    _ => {
                        self.err(
                            Diagnostic::error(Kind::Shape, "a schedule unit must be a scalar")
                                .at(u.span, "not a scalar"),
                        );
                        return None;
                    }
                }
            }
            None => None,
        };
        let dwell = match &s.dwell {
            Some(d) => Some(self.positive_time(d, "a dwell time")?),
            None => None,
        };
        if !ok {
            return None;
        }
        let mut ex = Expansion { rows: Vec::new(), vars: Vec::new(), failed: false, steps: 0 };
        self.expand(s, &s.items, &columns, unit, &mut ex);
        if ex.failed {
            return None;
        }
        if ex.rows.is_empty() {
            self.err(
                Diagnostic::error(Kind::Schedule, format!("schedule `{}` has no rows", s.name.name))
                    .at(s.name.span, "empty"),
            );
            return None;
        }
        let mut seen: HashMap<String, Span> = HashMap::new();
        let mut rows = Vec::new();
        let mut prev: Option<Vec<f64>> = None;
        for (label, lspan, cells, rdwell) in ex.rows {
            if let Some(first) = seen.get(&label) {
                let d = Diagnostic::error(Kind::Schedule, format!("row label `{label}` is used twice"))
                    .at(lspan, "repeated label")
                    .with_label(*first, "first used here");
                self.err(d);
                return None;
            }
            seen.insert(label.clone(), lspan);
            let mut values = Vec::with_capacity(cells.len());
            for (k, c) in cells.into_iter().enumerate() {
                match c {
                    Some(v) => values.push(v),
                    None => match &prev {
                        Some(p) => values.push(p[k]),
                        None => {
                            let d = Diagnostic::error(Kind::Schedule, "the first row cannot keep a previous value")
                                .at(lspan, "first row")
                                .with_note("`.` repeats the value of the row above");
                            self.err(d);
                            return None;
                        }
                    },
                }
            }
            prev = Some(values.clone());
            rows.push(ScheduleRow { label, values, dwell: rdwell.or(dwell) });
        }
        Some(Schedule { name: s.name.name.clone(), columns, rows, span: s.name.span })
    }

    pub(super) fn positive_time(&mut self, e: &ast::Expr, what: &'static str) -> Option<f64> {
        let v = self.const_scalar(e, Dim::TIME, what)?;
        if v <= 0.0 {
            self.err(Diagnostic::error(Kind::Value, format!("{what} must be positive")).at(e.span, "not positive"));
            return None;
        }
        Some(v)
    }

    fn expand(
        &mut self,
        s: &ast::ScheduleDecl,
        items: &[ast::SchedItem],
        columns: &[usize],
        unit: Option<(f64, Dim)>,
        ex: &mut Expansion,
    ) {
        for item in items {
            if ex.failed || ex.rows.len() > 100_000 {
                if !ex.failed {
                    self.err(
                        Diagnostic::error(Kind::Schedule, "a schedule may have at most 100000 rows")
                            .at(s.name.span, "too many rows"),
                    );
                }
                ex.failed = true;
                return;
            }
            match item {
                ast::SchedItem::Row(r) => self.row(s, r, columns, unit, ex),
                ast::SchedItem::For(g) => self.generate(s, g, 0, columns, unit, ex),
            }
        }
    }

    fn generate(
        &mut self,
        s: &ast::ScheduleDecl,
        g: &ast::Generator,
        k: usize,
        columns: &[usize],
        unit: Option<(f64, Dim)>,
        ex: &mut Expansion,
    ) {
        if k == g.vars.len() {
            self.expand(s, &g.items, columns, unit, ex);
            return;
        }
        let (name, values, span) = &g.vars[k];
        if ex.vars.iter().any(|(n, _)| *n == name.name) || columns.iter().any(|c| self.controls[*c].name == name.name) {
            let d = Diagnostic::error(Kind::Schedule, format!("loop variable `{}` hides another name", name.name))
                .at(*span, "rename it");
            self.err(d);
            ex.failed = true;
            return;
        }
        for v in values {
            ex.steps += 1;
            if ex.steps > MAX_LOOP_STEPS {
                let d = Diagnostic::error(
                    Kind::Schedule,
                    format!("the loops of a schedule may run at most {MAX_LOOP_STEPS} times in all"),
                )
                .at(g.span, "these loops run more often");
                self.err(d);
                ex.failed = true;
                return;
            }
            ex.vars.push((name.name.clone(), *v));
            self.generate(s, g, k + 1, columns, unit, ex);
            ex.vars.pop();
            if ex.failed {
                return;
            }
        }
    }

    fn row(
        &mut self,
        s: &ast::ScheduleDecl,
        r: &ast::Row,
        columns: &[usize],
        unit: Option<(f64, Dim)>,
        ex: &mut Expansion,
    ) {
        let label = match &r.label {
            ast::RowLabel::Int(i) => i.to_string(),
            ast::RowLabel::Name(n) => n.clone(),
            ast::RowLabel::Text(t) => match interpolate(t, &ex.vars) {
                Ok(l) => l,
                Err(v) => {
                    let d = Diagnostic::error(Kind::Schedule, format!("unknown loop variable `{v}` in row label"))
                        .at(r.label_span, "in this label");
                    self.err(d);
                    ex.failed = true;
                    return;
                }
            },
        };
        if r.cells.len() != columns.len() {
            let names: Vec<&str> = s.columns.iter().map(|c| c.name.as_str()).collect();
            let d = Diagnostic::error(
                Kind::Schedule,
                format!(
                    "row `{label}` has {} value{}, expected {} ({})",
                    r.cells.len(),
                    if r.cells.len() == 1 { "" } else { "s" },
                    columns.len(),
                    names.join(", ")
                ),
            )
            .at(r.span, format!("{} value{}", r.cells.len(), if r.cells.len() == 1 { "" } else { "s" }))
            .with_label(s.name.span, format!("columns: {}", names.join(", ")));
            // `0 deg` in a cell reads as two cells: a number and a name.
            let unit_cell = r.cells.iter().any(|c| {
                matches!(c, ast::Cell::Value(ast::Expr { kind: ast::ExprKind::Name { qualifier: None, name }, .. })
                    if crate::base::units::lookup(&name.name).is_some())
            });
            let d = if unit_cell {
                d.with_help(
                    "schedule values are plain numbers: give their unit once after the columns \
                     (`unit 1 deg`), or they are in each control's declared unit",
                )
            } else {
                d
            };
            self.err(d);
            ex.failed = true;
            return;
        }
        let vars = ex.vars.clone();
        let scope = Scope { loop_vars: &vars, ..Scope::constant("a schedule value") };
        let mut cells = Vec::with_capacity(columns.len());
        for (k, c) in r.cells.iter().enumerate() {
            let ctl_dim = self.controls[columns[k]].dim;
            match c {
                ast::Cell::Keep(_) => cells.push(None),
                ast::Cell::Value(e) => {
                    let Some((ir, ty)) = self.expr(e, &scope) else {
                        ex.failed = true;
                        return;
                    };
                    let Expr::Lit(Val::Scalar(mut v)) = ir else {
                        let d = Diagnostic::error(
                            Kind::Schedule,
                            format!("a schedule value must be a constant scalar, found {}", ty.shape),
                        )
                        .at(
                            e.span,
                            if ty.shape == Shape::Scalar {
                                "not a constant".to_string()
                            } else {
                                format!("{}", ty.shape)
                            },
                        );
                        self.err(d);
                        ex.failed = true;
                        return;
                    };
                    let mut dim = ty.dim;
                    if is_bare(e, &vars) {
                        // Bare numbers are in the schedule's unit, or else
                        // in the unit the control is declared in.
                        let (scale, udim) = unit.unwrap_or((self.controls[columns[k]].unit.scale, ctl_dim));
                        v *= scale;
                        dim = udim;
                    }
                    if dim != ctl_dim && !ty.zero {
                        let name = &self.controls[columns[k]].name;
                        let ctl_unit = &self.controls[columns[k]].unit.text;
                        let mut d = Diagnostic::error(
                            Kind::Unit,
                            format!("column `{name}` takes values in {ctl_unit}, found {dim}"),
                        )
                        .at(e.span, format!("in {dim}"));
                        if is_bare(e, &vars) {
                            d = d.with_help("the schedule's `unit` must be in the control's unit");
                        }
                        self.err(d);
                        ex.failed = true;
                        return;
                    }
                    cells.push(Some(v));
                }
            }
        }
        let dwell = match &r.dwell {
            Some(d) => match self.positive_time(d, "a dwell time") {
                Some(v) => Some(v),
                None => {
                    ex.failed = true;
                    return;
                }
            },
            None => None,
        };
        ex.rows.push((label, r.label_span, cells, dwell));
    }
}

/// An expanded row: label, label span, cells (`None` keeps the value above), dwell.
type ExpandedRow = (String, Span, Vec<Option<f64>>, Option<f64>);

struct Expansion {
    rows: Vec<ExpandedRow>,
    vars: Vec<(String, i64)>,
    failed: bool,
    /// Loop iterations so far, rows or not: nested loops over nothing
    /// must not run for ever either.
    steps: u64,
}

/// Loop iterations a schedule may take in all (rows are bounded apart).
const MAX_LOOP_STEPS: u64 = 1_000_000;

/// A cell written with numbers and loop variables only (no units, no named
/// constants) is in schedule units; anything else is an absolute value.
fn is_bare(e: &ast::Expr, vars: &[(String, i64)]) -> bool {
    use ast::ExprKind::*;
    match &e.kind {
        Number { unit, .. } => unit.is_none(),
        Name { qualifier: None, name } => vars.iter().any(|(n, _)| *n == name.name),
        Unary { expr, .. } | Paren(expr) => is_bare(expr, vars),
        Binary { op, lhs, rhs, .. } => {
            matches!(op, ast::BinOp::Add | ast::BinOp::Sub | ast::BinOp::Mul | ast::BinOp::Div)
                && is_bare(lhs, vars)
                && is_bare(rhs, vars)
        }
        _ => false,
    }
}

/// Replaces `{var}` with loop variable values.
fn interpolate(t: &str, vars: &[(String, i64)]) -> Result<String, String> {
    let mut out = String::new();
    let mut rest = t;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let after = &rest[open + 1..];
        let Some(close) = after.find('}') else {
            out.push_str(&rest[open..]);
            return Ok(out);
        };
        let name = after[..close].trim();
        match vars.iter().rev().find(|(n, _)| n == name) {
            Some((_, v)) => out.push_str(&v.to_string()),
            None => return Err(name.to_string()),
        }
        rest = &after[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}
