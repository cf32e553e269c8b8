//! Recordings, interval sets, corrections and exports: the declarations that
//! connect a model to real data files and to other tools' formats.
//!
//! Files are not opened here: checking resolves paths, names and units, and
//! the data layer ([`crate::engine::recording`]) reads the samples when a stage
//! needs them, with diagnostics located in the data file.

use super::types::{Shape, Ty};
use super::*;
use crate::base::settings::{self, DETECT, DETECT_THRESHOLDS, Settings};
use crate::lang::ir::Input;
use std::path::PathBuf;

impl<'a> Checker<'a> {
    /// The folder of the file a span is in: paths in a model are relative
    /// to the file that writes them, like imports.
    fn folder_of(&self, span: Span) -> PathBuf {
        self.sources.get(span.file).and_then(|f| f.path.parent().map(|p| p.to_path_buf())).unwrap_or_default()
    }

    pub(super) fn recording(&mut self, r: &ast::RecordingDecl) -> Option<Recording> {
        let errors = self.sink.diags.len();
        if r.on.is_none() && r.path.trim().is_empty() {
            let d = Diagnostic::error(Kind::Data, "a recording needs a file").at(r.path_span, "empty path");
            self.err(d);
        }
        let path = if r.on.is_some() { PathBuf::new() } else { self.folder_of(r.path_span).join(&r.path) };
        let motion = self.motion(r);
        let skip = match r.skip {
            Some((n, span)) if !(0..=1_000_000).contains(&n) => {
                let d = Diagnostic::error(Kind::Value, "`skip` must be between 0 and 1000000 lines")
                    .at(span, "out of range");
                self.err(d);
                0
            }
            Some((n, _)) => n as usize,
            None => 0,
        };
        let columns = r.columns.as_ref().map(|(cols, _)| {
            let mut names: Vec<String> = Vec::new();
            for c in cols {
                if names.contains(&c.name) {
                    let d = Diagnostic::error(Kind::Data, format!("column `{}` is named twice", c.name))
                        .at(c.span, "again");
                    self.err(d);
                }
                names.push(c.name.clone());
            }
            names
        });
        let rate = r.rate.as_ref().and_then(|e| {
            let v = self.const_scalar(e, Dim::TIME.inv(), "a sample rate")?;
            if v <= 0.0 {
                self.err(Diagnostic::error(Kind::Value, "a sample rate must be positive").at(e.span, "not positive"));
                return None;
            }
            Some(v)
        });
        let time = r.time.as_ref().and_then(|(col, unit)| {
            let u = self.resolve_unit(unit)?;
            if u.dim != Dim::TIME {
                let d = Diagnostic::error(Kind::Unit, format!("the time column needs a time unit, found {}", u.text))
                    .at(unit.span, format!("{} is {}", u.text, u.dim));
                self.err(d);
                return None;
            }
            Some((col.name.clone(), u.scale))
        });
        // A bad `data` line costs only that line: the recording is still
        // checked against, so interval sets and stages on it report their
        // own errors too (the model fails either way).
        let fatal = self.sink.diags.len() > errors;
        let mut data: Vec<(usize, Vec<String>)> = Vec::new();
        for (ch, cols, span) in &r.data {
            let Some((Entry::Channel(c), _)) = self.names.get(&ch.name).copied() else {
                if !self.poisoned.contains(&ch.name) {
                    let cands: Vec<String> = self
                        .names
                        .iter()
                        .filter(|(_, (e, _))| matches!(e, Entry::Channel(_)))
                        .map(|(n, _)| n.clone())
                        .collect();
                    let mut d = Diagnostic::error(Kind::Name, format!("`{}` is not a measured channel", ch.name))
                        .at(ch.span, "declare it with `measure`");
                    if let Some(s) = suggest::closest(&ch.name, cands.iter().map(|s| s.as_str())) {
                        d = d.with_help(format!("did you mean `{s}`?"));
                    }
                    self.err(d);
                }
                continue;
            };
            self.channel_type(c)?;
            if data.iter().any(|(k, _)| *k == c) {
                let d = Diagnostic::error(Kind::Data, format!("`{}` is read twice from this recording", ch.name))
                    .at(*span, "again");
                self.err(d);
                continue;
            }
            let want = self.channels[c].len();
            if cols.len() != want {
                let d = Diagnostic::error(
                    Kind::Shape,
                    format!(
                        "`{}` has {want} component{}, but {} column{} are given",
                        ch.name,
                        plural(want),
                        cols.len(),
                        plural(cols.len())
                    ),
                )
                .at(*span, format!("{} column{}", cols.len(), plural(cols.len())))
                .with_label(self.channels[c].span, "declared here");
                self.err(d);
                continue;
            }
            data.push((c, cols.iter().map(|c| c.name.clone()).collect()));
        }
        if r.data.is_empty() {
            let d = Diagnostic::error(Kind::Data, format!("recording `{}` feeds no channel", r.name.name))
                .at(r.name.span, "no `data` line")
                .with_help("add `data CHANNEL = column, column, ...`");
            self.err(d);
        }
        if r.on.is_some() {
            self.motion_data(r, &data);
        }
        if fatal {
            return None;
        }
        // A simulated recording read from a file (`--recording NAME=FILE`)
        // has the columns `calc simulate` writes: a header, the time in s
        // and the labels, then the declared data columns.
        let (time, label) = match &motion {
            Some(_) => (Some((MOTION_TIME.to_string(), 1.0)), Some(MOTION_LABEL.to_string())),
            None => (time, r.label.as_ref().map(|l| l.name.clone())),
        };
        Some(Recording {
            name: r.name.name.clone(),
            path,
            skip,
            columns,
            rate,
            time,
            label,
            data,
            motion,
            span: r.name.span,
            path_span: r.path_span,
        })
    }

    /// `recording NAME on SCHEDULE { rate R  move T ... }`: the schedule,
    /// the move time, and the file-format lines a simulation does not take.
    fn motion(&mut self, r: &ast::RecordingDecl) -> Option<Motion> {
        let on = r.on.as_ref()?;
        let misplaced = |this: &mut Self, what: &str, span: Span| {
            let d = Diagnostic::error(Kind::Data, format!("`{what}` describes a file; recording `{}` is simulated", r.name.name))
                .at(span, "not for a simulated recording")
                .with_note(format!(
                    "a file given with `--recording {}=FILE` has the columns `calc simulate` writes: `{MOTION_TIME}` (s), `{MOTION_LABEL}`, then the `data` columns",
                    r.name.name
                ));
            this.err(d);
        };
        if let Some((_, span)) = r.skip {
            misplaced(self, "skip", span);
        }
        if let Some((_, span)) = &r.columns {
            misplaced(self, "columns", *span);
        }
        if let Some((col, _)) = &r.time {
            misplaced(self, "time", col.span);
        }
        if let Some(l) = &r.label {
            misplaced(self, "label", l.span);
        }
        let schedule = match self.schedule_names.get(&on.name).copied() {
            Some((i, _)) => Some(i),
            None => {
                let cands: Vec<&str> = self.schedule_names.keys().map(|s| s.as_str()).collect();
                let mut d = Diagnostic::error(Kind::Name, format!("unknown schedule `{}`", on.name))
                    .at(on.span, "not declared");
                if let Some(s) = suggest::closest(&on.name, cands) {
                    d = d.with_help(format!("did you mean `{s}`?"));
                }
                self.err(d);
                None
            }
        };
        if r.rate.is_none() {
            let d = Diagnostic::error(Kind::Data, format!("simulated recording `{}` needs a sample rate", r.name.name))
                .at(r.name.span, "no `rate`")
                .with_help("add `rate 100 Hz`");
            self.err(d);
        }
        let move_time = match &r.move_time {
            Some(e) => {
                let v = self.const_scalar(e, Dim::TIME, "a move time")?;
                if !(v > 0.0 && v <= 1e9) {
                    self.err(
                        Diagnostic::error(Kind::Value, "a move must take a positive time").at(e.span, "not positive"),
                    );
                    return None;
                }
                v
            }
            None => {
                let d =
                    Diagnostic::error(Kind::Data, format!("simulated recording `{}` needs a move time", r.name.name))
                        .at(r.name.span, "no `move`")
                        .with_help("add `move 2 s`: the time each move from one position to the next takes");
                self.err(d);
                return None;
            }
        };
        let schedule = schedule?;
        if let Some(Some(sc)) = self.schedules.get(schedule) {
            if sc.rows.is_empty() {
                return None;
            }
            if let Some(row) = sc.rows.iter().find(|row| row.dwell.is_none()) {
                let d = Diagnostic::error(
                    Kind::Data,
                    format!("row `{}` of schedule `{}` has no dwell time", row.label, sc.name),
                )
                .at(on.span, "each position is held for its dwell time")
                .with_help("give the schedule or the row a `dwell`");
                self.err(d);
                return None;
            }
        }
        Some(Motion { schedule, move_time })
    }

    /// The channels a simulated recording feeds need models, and their
    /// columns must not be the time or label column.
    fn motion_data(&mut self, r: &ast::RecordingDecl, data: &[(usize, Vec<String>)]) {
        for ((c, cols), (ch, _, span)) in data.iter().zip(&r.data) {
            if self.channels[*c].model.is_none() {
                let d = Diagnostic::error(Kind::Data, format!("`{}` has no model, so it cannot be simulated", ch.name))
                    .at(*span, "fed by a simulated recording")
                    .with_label(self.channels[*c].span, "declared without `= MODEL`");
                self.err(d);
            }
            if let Some(bad) = cols.iter().find(|n| *n == MOTION_TIME || *n == MOTION_LABEL) {
                let d = Diagnostic::error(
                    Kind::Data,
                    format!("column `{bad}` is the time or label column of a simulated recording"),
                )
                .at(*span, "name it otherwise");
                self.err(d);
            }
        }
    }

    pub(super) fn interval_set(&mut self, iv: &ast::IntervalsDecl) -> Option<IntervalSet> {
        let errors = self.sink.diags.len();
        let mut later: Vec<Diagnostic> = Vec::new();
        let rec = match self.recording_names.get(&iv.recording.name).copied() {
            Some((i, _)) => i,
            None => {
                let cands: Vec<&str> = self.recording_names.keys().map(|s| s.as_str()).collect();
                let mut d = Diagnostic::error(Kind::Name, format!("unknown recording `{}`", iv.recording.name))
                    .at(iv.recording.span, "not declared");
                if let Some(s) = suggest::closest(&iv.recording.name, cands) {
                    d = d.with_help(format!("did you mean `{s}`?"));
                }
                self.err(d);
                return None;
            }
        };
        // The recording has errors of its own: say nothing more.
        let recording = self.recordings.get(rec).cloned().flatten()?;
        let source = match &iv.source {
            ast::IntervalSource::Labels(only, span) => {
                if recording.label.is_none() {
                    let d =
                        Diagnostic::error(Kind::Data, format!("recording `{}` has no label column", recording.name))
                            .at(*span, "labels needed here")
                            .with_label(recording.span, "add `label COLUMN` to this recording");
                    self.err(d);
                }
                let mut keep: Vec<String> = Vec::new();
                for l in only {
                    if keep.contains(&l.name) {
                        // Harmless for what follows: reported after the
                        // set is built.
                        later.push(
                            Diagnostic::error(Kind::Data, format!("label `{}` is listed twice", l.name))
                                .at(l.span, "again"),
                        );
                        continue;
                    }
                    keep.push(l.name.clone());
                }
                IntervalSource::Labels { only: (!keep.is_empty()).then_some(keep) }
            }
            ast::IntervalSource::File(path, span) => {
                if path.trim().is_empty() {
                    self.err(Diagnostic::error(Kind::Data, "an interval file needs a path").at(*span, "empty path"));
                }
                IntervalSource::File(self.folder_of(*span).join(path), *span)
            }
            ast::IntervalSource::Detect { channel, settings, .. } => {
                let c = match self.names.get(&channel.name).copied() {
                    Some((Entry::Channel(c), _)) if recording.data.iter().any(|(k, _)| *k == c) => Some(c),
                    _ => {
                        let fed: Vec<&str> =
                            recording.data.iter().map(|(k, _)| self.channels[*k].name.as_str()).collect();
                        let d = Diagnostic::error(
                            Kind::Data,
                            format!("recording `{}` does not feed `{}`", recording.name, channel.name),
                        )
                        .at(channel.span, "not a channel of this recording")
                        .with_note(format!("it feeds: {}", fed.join(", ")));
                        self.err(d);
                        None
                    }
                };
                let settings = self.detect_settings(settings);
                match (c, settings) {
                    (Some(channel), Some(settings)) => IntervalSource::Detect { channel, settings },
                    _ => return None,
                }
            }
        };
        let schedule = match &iv.schedule {
            Some(s) => match self.schedule_names.get(&s.name).copied() {
                Some((i, _)) => Some(i),
                None => {
                    let d = Diagnostic::error(Kind::Name, format!("unknown schedule `{}`", s.name))
                        .at(s.span, "not declared");
                    self.err(d);
                    None
                }
            },
            None => None,
        };
        let failed = self.sink.diags.len() > errors;
        later.into_iter().for_each(|d| self.err(d));
        if failed {
            return None;
        }
        Some(IntervalSet { name: iv.name.name.clone(), recording: rec, source, schedule, span: iv.name.span })
    }

    fn detect_settings(&mut self, settings: &[ast::Setting]) -> Option<DetectSettings> {
        let mut values = settings::defaults(DETECT);
        let mut thresholds = DETECT_THRESHOLDS.to_vec();
        let mut seen: Vec<String> = Vec::new();
        let mut ok = true;
        for s in settings {
            if seen.contains(&s.name.name) {
                let d = Diagnostic::error(Kind::Stage, format!("setting `{}` is given twice", s.name.name))
                    .at(s.name.span, "again");
                self.err(d);
                ok = false;
                continue;
            }
            seen.push(s.name.name.clone());
            if s.name.name == "thresholds" {
                let Some((v, dim, _)) = self.const_expr(&s.value, &Scope::constant("the thresholds")) else {
                    ok = false;
                    continue;
                };
                let xs = v.elems().to_vec();
                if !dim.is_none() || xs.is_empty() || xs.iter().any(|x| !(*x > 0.0 && x.is_finite())) {
                    let d = Diagnostic::error(
                        Kind::Value,
                        "`thresholds` must be positive numbers (multiples of the initial variance)",
                    )
                    .at(s.value.span, "not a list of positive numbers");
                    self.err(d);
                    ok = false;
                    continue;
                }
                thresholds = xs;
                continue;
            }
            let Some(i) = DETECT.iter().position(|x| x.name == s.name.name) else {
                let mut names: Vec<&str> = DETECT.iter().map(|x| x.name).collect();
                names.push("thresholds");
                let mut d = Diagnostic::error(Kind::Stage, format!("`detect` has no setting `{}`", s.name.name))
                    .at(s.name.span, "unknown setting")
                    .with_note(format!("settings of `detect`: {}", names.join(", ")));
                if let Some(c) = suggest::closest(&s.name.name, names) {
                    d = d.with_help(format!("did you mean `{c}`?"));
                }
                self.err(d);
                ok = false;
                continue;
            };
            let dim = if DETECT[i].name == "init" { Dim::TIME } else { Dim::NONE };
            let Some(v) = self.const_scalar(&s.value, dim, "a detector setting") else {
                ok = false;
                continue;
            };
            if let Err(msg) = DETECT[i].validate(v) {
                self.err(Diagnostic::error(Kind::Value, msg.clone()).at(s.value.span, msg));
                ok = false;
                continue;
            }
            if DETECT[i].name == "window" && (v as usize).is_multiple_of(2) {
                let d = Diagnostic::error(Kind::Value, "`window` must be odd (centred on each sample)")
                    .at(s.value.span, "even");
                self.err(d);
                ok = false;
                continue;
            }
            values[i] = v;
        }
        ok.then(|| DetectSettings { thresholds, ..DetectSettings::from_values(&values) })
    }

    pub(super) fn correction(&mut self, c: &ast::CorrectDecl) -> Option<Correction> {
        let labels = self.labels(c.labels.as_ref(), &c.name.name);
        let unit = self.resolve_unit(&c.unit);
        let scope = Scope { ctx: Ctx::Stage, ..Scope::model("a correction") };
        let r = self.expr(&c.value, &scope);
        let (labels, unit, (expr, ty)) = (labels?, unit?, r?);
        let want = if labels.is_empty() { Shape::Scalar } else { Shape::Vector(labels.len()) };
        if ty.shape != want {
            let d = Diagnostic::error(
                Kind::Shape,
                format!("`{}` is declared as {want} but its expression is {}", c.name.name, ty.shape),
            )
            .at(c.value.span, format!("{}", ty.shape));
            self.err(d);
            return None;
        }
        if !ty.fits(unit.dim) {
            self.err(super::decls::unit_mismatch(c.value.span, "the correction", unit.dim, ty.dim));
            return None;
        }
        let mut bad = None;
        expr.visit_inputs(self.env(), &mut |i| {
            if matches!(i, Input::Control(_) | Input::Time | Input::Estimate(..)) {
                bad = Some(i);
            }
        });
        if bad.is_some() {
            let d = Diagnostic::error(Kind::Value, "a correction may read measured channels and parameters only")
                .at(c.value.span, "reads a control, the time or a stage estimate");
            self.err(d);
            return None;
        }
        Some(Correction { name: c.name.name.clone(), labels, unit, expr, span: c.name.span })
    }

    pub(super) fn export(&mut self, e: &ast::ExportDecl) -> Option<Export> {
        let errors = self.sink.diags.len();
        let mut items: Vec<(String, ExportValue)> = Vec::new();
        for it in &e.items {
            if items.iter().any(|(k, _)| *k == it.key) {
                let d =
                    Diagnostic::error(Kind::Name, format!("key \"{}\" is exported twice", it.key)).at(it.span, "again");
                self.err(d);
                continue;
            }
            let value = match &it.value {
                ast::ExportValue::Text(t) => ExportValue::Text(t.clone()),
                ast::ExportValue::Null => ExportValue::Null,
                ast::ExportValue::Expr(x, unit) => {
                    let Some((expr, ty)) = self.expr(x, &Scope::model("an exported value")) else { continue };
                    if ty.shape == Shape::Bool {
                        self.err(
                            Diagnostic::error(Kind::Shape, "an exported value is a number").at(x.span, "a condition"),
                        );
                        continue;
                    }
                    let scale = match unit {
                        Some(u) => {
                            let Some(u) = self.resolve_unit(u) else { continue };
                            if !ty.fits(u.dim) {
                                self.err(super::decls::unit_mismatch(x.span, "the exported value", u.dim, ty.dim));
                                continue;
                            }
                            u.scale
                        }
                        None => {
                            if !ty.dim.is_none() && !ty.zero {
                                let d = Diagnostic::error(
                                    Kind::Unit,
                                    format!("say which unit to write this value in (it is in {})", ty.dim),
                                )
                                .at(x.span, format!("in {}", ty.dim))
                                .with_help("add `in UNIT` after the expression");
                                self.err(d);
                                continue;
                            }
                            1.0
                        }
                    };
                    let mut bad = false;
                    expr.visit_inputs(self.env(), &mut |i| bad |= !matches!(i, Input::Param(_)));
                    if bad {
                        let d = Diagnostic::error(Kind::Value, "an exported value may read parameters only")
                            .at(x.span, "reads data or a control");
                        self.err(d);
                        continue;
                    }
                    ExportValue::Number { expr, scale }
                }
            };
            items.push((it.key.clone(), value));
        }
        if self.sink.diags.len() > errors {
            return None;
        }
        Some(Export { format: e.format.name.clone(), items, span: e.format.span })
    }

    /// Checks an aggregate: `mean(EXPR in a, b)` over the intervals of the
    /// stage's interval set, or `rotation(RATE in between)` in a stage on
    /// pairs.
    pub(super) fn aggregate(
        &mut self,
        e: &ast::Expr,
        func: &ast::Expr,
        args: &[ast::Expr],
        over: &[ast::Ident],
        scope: &Scope,
    ) -> Option<(Expr, Ty)> {
        let kind = match &func.kind {
            ast::ExprKind::Name { qualifier: None, name } => match name.name.as_str() {
                "mean" => Some(AggKind::Mean),
                "sum" => Some(AggKind::Sum),
                "integral" => Some(AggKind::Integral),
                "rotation" => Some(AggKind::Rotation),
                _ => None,
            },
            _ => None,
        };
        let Some(kind) = kind else {
            let d =
                Diagnostic::error(Kind::Name, "only `mean`, `sum`, `integral` and `rotation` aggregate over intervals")
                    .at(func.span, "not an aggregate")
                    .with_note("`f(x in a, b)` applies f to the samples of the intervals labelled a and b");
            self.err(d);
            return None;
        };
        let Some((set, pairs)) =
            scope.stage.and_then(|s| s.intervals.map(|i| (i, s.pairs))).filter(|_| scope.agg != AggMode::No)
        else {
            let d =
                Diagnostic::error(Kind::Stage, format!("`{}(... in ...)` needs the samples of intervals", kind.name()))
                    .at(e.span, format!("not available in {}", scope.what))
                    .with_note(
                        "aggregates work in stages `on` an interval set, in observations, `let`s and `set` lines",
                    );
            self.err(d);
            return None;
        };
        if args.len() != 1 {
            let d = Diagnostic::error(Kind::Arity, format!("`{}` takes one expression before `in`", kind.name()))
                .at(e.span, format!("{} expressions", args.len()));
            self.err(d);
            return None;
        }
        let select = self.aggregate_select(kind, over, set, pairs, e.span)?;
        // The argument is evaluated on each sample: data and parameters,
        // no controls, no nested aggregates.
        let inner = Scope { agg: AggMode::No, what: "an aggregated expression", ..*scope };
        let (arg, ty) = self.expr(&args[0], &inner)?;
        let shape_ok = match kind {
            AggKind::Rotation => ty.shape == Shape::Vector(3),
            _ => matches!(ty.shape, Shape::Scalar | Shape::Vector(_)),
        };
        if !shape_ok {
            let want = if kind == AggKind::Rotation { "an angular rate, a 3-vector" } else { "scalars or vectors" };
            let d = Diagnostic::error(Kind::Shape, format!("`{}` integrates {want}, found {}", kind.name(), ty.shape))
                .at(args[0].span, format!("{}", ty.shape));
            self.err(d);
            return None;
        }
        if kind == AggKind::Rotation && ty.dim != Dim::TIME.inv() {
            let d = Diagnostic::error(Kind::Unit, format!("`rotation` integrates an angular rate, found `{}`", ty.dim))
                .at(args[0].span, "not a rate (rad/s)")
                .with_note("the expression is the angular rate of the moving frame in its own axes");
            self.err(d);
            return None;
        }
        let mut reads_params = false;
        let mut bad = None;
        arg.visit_inputs(self.env(), &mut |i| match i {
            Input::Param(_) => reads_params = true,
            Input::Control(_) | Input::Time | Input::Sigma(_) => bad = Some("reads a control or the time"),
            Input::Aggregate(..) => bad = Some("reads another aggregate"),
            _ => {}
        });
        if let Some(why) = bad {
            let d =
                Diagnostic::error(Kind::Value, "an aggregated expression may read recorded data and parameters only")
                    .at(args[0].span, why);
            self.err(d);
            return None;
        }
        let (shape, dim) = match kind {
            AggKind::Integral => (ty.shape, ty.dim.times(Dim::TIME)),
            AggKind::Rotation => (Shape::Matrix(3, 3), Dim::NONE),
            _ => (ty.shape, ty.dim),
        };
        let len = shape.n_elems();
        let id = self.aggregates.len();
        self.aggregates.push(Aggregate { kind, arg, select, set, len, reads_params, span: e.span });
        let scalar = shape == Shape::Scalar;
        let rows = match shape {
            Shape::Matrix(r, _) => Some(r),
            _ => None,
        };
        Some((Expr::Aggregate { id, len, scalar, rows }, Ty::new(shape, dim, false)))
    }

    /// What `in ...` of an aggregate selects: labels of the set (which must
    /// be positions of its schedule, when it has one) or, in a stage on
    /// pairs, `prev`, `next` or `between`.
    fn aggregate_select(
        &mut self,
        kind: AggKind,
        over: &[ast::Ident],
        set: usize,
        pairs: bool,
        span: Span,
    ) -> Option<Select> {
        let relative = |l: &ast::Ident| match l.name.as_str() {
            "prev" => Some(Select::Prev),
            "next" => Some(Select::Next),
            "between" => Some(Select::Between),
            _ => None,
        };
        if let Some(l) = over.iter().find(|l| relative(l).is_some()) {
            if !pairs {
                let d =
                    Diagnostic::error(Kind::Stage, format!("`{}` selects samples only in a stage on pairs", l.name))
                        .at(l.span, "not a stage on pairs")
                        .with_help("write the stage as `stage NAME on SET pairs { ... }`");
                self.err(d);
                return None;
            }
            if over.len() > 1 {
                let d = Diagnostic::error(Kind::Stage, format!("`{}` stands alone after `in`", l.name))
                    .at(span, "pooled with other intervals")
                    .with_note("`prev`, `next` and `between` each select the samples of one part of the row's pair");
                self.err(d);
                return None;
            }
            return relative(l);
        }
        if kind == AggKind::Rotation && over.len() != 1 {
            let d = Diagnostic::error(Kind::Stage, "`rotation` integrates over one interval")
                .at(span, format!("{} intervals", over.len()))
                .with_note("the samples of several intervals are not one motion");
            self.err(d);
            return None;
        }
        if let Some(Some(sched)) = self.interval_sets.get(set).map(|s| s.as_ref().and_then(|s| s.schedule))
            && let Some(Some(sc)) = self.schedules.get(sched)
        {
            for l in over {
                if !sc.rows.iter().any(|r| r.label == l.name) {
                    let cands: Vec<&str> = sc.rows.iter().map(|r| r.label.as_str()).collect();
                    let mut d =
                        Diagnostic::error(Kind::Name, format!("`{}` is not a row of schedule `{}`", l.name, sc.name))
                            .at(l.span, "no such interval");
                    if let Some(c) = suggest::closest(&l.name, cands) {
                        d = d.with_help(format!("did you mean `{c}`?"));
                    }
                    self.err(d);
                    return None;
                }
            }
        }
        Some(Select::Labels(over.iter().map(|l| l.name.clone()).collect()))
    }
}

fn plural(n: usize) -> &'static str {
    if n == 1 { "" } else { "s" }
}
