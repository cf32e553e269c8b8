//! Columns: what is lined up after the spaces of [`layout`](super::layout)
//! are set. Only constructs written wholly on their lines are aligned, so
//! the columns that visual indentation measured stay where they were.
//!
//! - A schedule's rows (those of one body, each on a line of its own):
//!   integer labels right-aligned, other labels left-aligned; a column of
//!   numbers and keep marks right-aligned with room for a sign, any other
//!   column left-aligned with a sign hanging left of it.
//! - A matrix written one row a line (`[[a, b],` then `[c, d]]`): its cells
//!   in columns, signs hanging left, as a schedule's.
//! - The `=` of consecutive one-line `param` (or `const`) declarations, and
//!   of other statements of one kind (`let`, `truth`) the user lined up.
//! - Trailing comments of consecutive lines: in one column, the farthest
//!   one of them was written at (relative to its line's indentation) or
//!   just after the longest code.

use super::layout::{Line, column};
use crate::lang::syntax::Rule;
use crate::lang::syntax::tokens::{Token, TokenKind};

pub(super) fn columns(text: &str, toks: &[Token], lines: &mut [Line]) {
    let mut line_of = vec![usize::MAX; toks.len()];
    for (k, l) in lines.iter().enumerate() {
        for &t in &l.toks {
            line_of[t] = k;
        }
    }
    let a = Aligner { text, toks, line_of };
    a.schedules(lines);
    a.matrices(lines);
    a.equals(lines);
    a.comments(lines);
}

struct Aligner<'a> {
    text: &'a str,
    toks: &'a [Token],
    /// The line of each code token.
    line_of: Vec<usize>,
}

/// One cell of a row: its tokens (indices into the line's tokens), width
/// and whether it starts with a sign.
#[derive(Clone, Copy)]
struct Cell {
    from: usize,
    width: usize,
    signed: bool,
    number: bool,
}

/// Paddings of one column of cells.
struct Column {
    width: usize,
    number: bool,
    sign: bool,
}

impl Column {
    fn of<'c>(cells: impl Iterator<Item = &'c Cell>, numbers: bool) -> Column {
        let cells: Vec<&Cell> = cells.collect();
        let number = numbers && cells.iter().all(|c| c.number);
        let sign = cells.iter().any(|c| c.signed);
        let width = if number {
            cells.iter().map(|c| c.width - usize::from(c.signed)).max().unwrap_or(0) + 1
        } else {
            cells.iter().map(|c| c.width + usize::from(sign && !c.signed)).max().unwrap_or(0)
        };
        Column { width, number, sign }
    }

    /// Spaces before and after a cell.
    fn pad(&self, c: &Cell) -> (usize, usize) {
        if self.number {
            (self.width.saturating_sub(c.width), 0)
        } else {
            let left = usize::from(self.sign && !c.signed);
            (left, self.width.saturating_sub(left + c.width))
        }
    }
}

impl Aligner<'_> {
    fn is_code(&self, i: usize) -> bool {
        self.toks[i].kind != TokenKind::Comment
    }

    /// Whether every code token of the pair at `path[depth]` of token `i`'s
    /// path is on line `k`: the pair's tokens are contiguous, so it is
    /// enough that the code tokens just outside the line are not in it.
    fn whole_on_line(&self, lines: &[Line], k: usize, pair: (Rule, u32)) -> bool {
        let l = &lines[k];
        let (Some(&first), Some(&last)) = (l.toks.first(), l.toks.last()) else { return false };
        let inside = |i: usize| self.toks[i].path.contains(&pair);
        let before = (0..first).rev().find(|&i| self.is_code(i));
        let after = (last + 1..self.toks.len()).find(|&i| self.is_code(i));
        !before.is_some_and(inside) && !after.is_some_and(inside)
    }

    fn schedules(&self, lines: &mut [Line]) {
        let mut tables: Vec<((Rule, u32), Vec<usize>)> = Vec::new();
        for k in 0..lines.len() {
            let Some(&first) = lines[k].toks.first() else { continue };
            let t = &self.toks[first];
            let Some(depth) = t.path.iter().rposition(|p| p.0 == Rule::row) else { continue };
            if !t.stmt || depth == 0 {
                continue;
            }
            let (row, body) = (t.path[depth], t.path[depth - 1]);
            let alone = lines[k].toks.iter().all(|&i| self.toks[i].path.get(depth) == Some(&row));
            if !alone || !self.whole_on_line(lines, k, row) {
                continue;
            }
            match tables.iter_mut().find(|(b, _)| *b == body) {
                Some((_, rows)) => rows.push(k),
                None => tables.push((body, vec![k])),
            }
        }
        for (_, rows) in tables {
            self.table(lines, &rows);
        }
    }

    /// Lines up the rows on lines `rows` of one schedule body.
    fn table(&self, lines: &mut [Line], rows: &[usize]) {
        struct Row {
            line: usize,
            label: usize,
            integer: bool,
            cells: Vec<Cell>,
            /// Index of the first token after the cells, if any.
            rest: Option<usize>,
        }
        let mut parsed = Vec::new();
        for &k in rows {
            let l = &lines[k];
            let tok = |j: usize| &self.toks[l.toks[j]];
            let Some(depth) = tok(0).path.iter().rposition(|p| p.0 == Rule::row) else { return };
            let Some(colon) = (0..l.toks.len())
                .find(|&j| !tok(j).pair && tok(j).text(self.text) == ":" && tok(j).path.len() == depth + 1)
            else {
                return;
            };
            let mut cells: Vec<Cell> = Vec::new();
            let mut rest = None;
            let mut current = None;
            for j in colon + 1..l.toks.len() {
                let t = tok(j);
                match t.path.get(depth + 1) {
                    Some(&(Rule::cell, id)) => {
                        if current != Some(id) {
                            current = Some(id);
                            let text = t.text(self.text);
                            cells.push(Cell {
                                from: j,
                                width: 0,
                                signed: text.starts_with(['-', '+']),
                                number: matches!(t.rule(), Some(Rule::signed_number | Rule::keep_mark)),
                            });
                        } else if let Some(c) = cells.last_mut() {
                            c.number = false;
                        }
                    }
                    _ => {
                        rest = Some(j);
                        break;
                    }
                }
            }
            let ends: Vec<usize> = cells.iter().skip(1).map(|c| c.from).chain([rest.unwrap_or(l.toks.len())]).collect();
            for (c, end) in cells.iter_mut().zip(ends) {
                c.width = l.width_of(self.text, self.toks, c.from, end);
            }
            parsed.push(Row {
                line: k,
                label: l.width_of(self.text, self.toks, 0, colon + 1),
                integer: colon == 1 && tok(0).rule() == Some(Rule::integer),
                cells,
                rest,
            });
        }
        let label_width = parsed.iter().map(|r| r.label).max().unwrap_or(0);
        let right = parsed.iter().all(|r| r.integer);
        let ncols = parsed.iter().map(|r| r.cells.len()).max().unwrap_or(0);
        let cols: Vec<Column> =
            (0..ncols).map(|c| Column::of(parsed.iter().filter_map(|r| r.cells.get(c)), true)).collect();
        for r in &parsed {
            let l = &mut lines[r.line];
            let label_pad = label_width - r.label;
            let mut pad_right = if right { 0 } else { label_pad };
            if right {
                l.lead = label_pad;
            }
            for (c, cell) in r.cells.iter().enumerate() {
                let (left, rgt) = cols[c].pad(cell);
                l.gaps[cell.from] = 1 + pad_right + left;
                pad_right = rgt;
            }
            if let Some(j) = r.rest {
                l.gaps[j] = 1;
            }
        }
    }

    fn matrices(&self, lines: &mut [Line]) {
        for (i, t) in self.toks.iter().enumerate() {
            if t.kind == TokenKind::Open
                && !t.pair
                && t.rule() == Some(Rule::vector_lit)
                && self.text[t.start..].starts_with('[')
                && let Some(&(_, id)) = t.path.last()
            {
                self.matrix(lines, i, (Rule::vector_lit, id), t.path.len() - 1);
            }
        }
    }

    /// Lines up the matrix whose `[` is token `open`, if it is written one
    /// row a line.
    fn matrix(&self, lines: &mut [Line], open: usize, v: (Rule, u32), depth: usize) {
        // The elements: runs of tokens under one `expr` child of `v`.
        let mut elems: Vec<(usize, usize)> = Vec::new(); // token ranges
        let mut current = None;
        for j in open + 1..self.toks.len() {
            let t = &self.toks[j];
            if t.path.get(depth) != Some(&v) {
                break;
            }
            if !self.is_code(j) {
                continue;
            }
            match t.path.get(depth + 1) {
                Some(&(Rule::expr, id)) if t.path.len() > depth + 1 => {
                    if current != Some(id) {
                        current = Some(id);
                        elems.push((j, j));
                    }
                    if let Some(e) = elems.last_mut() {
                        e.1 = j;
                    }
                }
                _ => current = None,
            }
        }
        if elems.len() < 2 {
            return;
        }
        // Each element a vector literal alone on its line, the first on the
        // line of the bracket.
        let mut rows = Vec::new();
        for (n, &(from, to)) in elems.iter().enumerate() {
            let f = &self.toks[from];
            let k = self.line_of[from];
            if k == usize::MAX || self.line_of[to] != k {
                return;
            }
            let starts = lines[k].toks.first() == Some(&from);
            if (n == 0) != (self.line_of[open] == k) || (n > 0 && !starts) {
                return;
            }
            if !(f.kind == TokenKind::Open && f.rule() == Some(Rule::vector_lit)) {
                return;
            }
            let Some(&inner) = f.path.last() else { return };
            let last = &self.toks[to];
            if !(last.kind == TokenKind::Close && last.path.last() == Some(&inner)) {
                return;
            }
            rows.push((k, from, to, inner, f.path.len() - 1));
        }
        // Cells of each row: an element of the inner vector and its comma.
        let mut table: Vec<(usize, Vec<Cell>, usize)> = Vec::new(); // (line, cells, index of `]`)
        for &(k, from, to, inner, d) in &rows {
            let l = &lines[k];
            let pos = |tok: usize| l.toks.iter().position(|&x| x == tok);
            let (Some(open_at), Some(close_at)) = (pos(from), pos(to)) else { return };
            let mut cells: Vec<Cell> = Vec::new();
            let mut current = None;
            for j in open_at + 1..close_at {
                let t = &self.toks[l.toks[j]];
                if let Some(&(Rule::expr, id)) = t.path.get(d + 1)
                    && t.path.get(d) == Some(&inner)
                    && current != Some(id)
                {
                    current = Some(id);
                    cells.push(Cell { from: j, width: 0, signed: t.rule() == Some(Rule::neg_op), number: false });
                }
            }
            let ends: Vec<usize> = cells.iter().skip(1).map(|c| c.from).chain([close_at]).collect();
            for (c, end) in cells.iter_mut().zip(ends) {
                c.width = l.width_of(self.text, self.toks, c.from, end);
            }
            table.push((k, cells, close_at));
        }
        let ncols = table.iter().map(|r| r.1.len()).max().unwrap_or(0);
        let cols: Vec<Column> =
            (0..ncols).map(|c| Column::of(table.iter().filter_map(|r| r.1.get(c)), false)).collect();
        for (k, cells, close_at) in table {
            let l = &mut lines[k];
            let mut pad_right = 0;
            for (c, cell) in cells.iter().enumerate() {
                let (left, right) = cols[c].pad(cell);
                l.gaps[cell.from] = if c == 0 { left } else { 1 + pad_right + left };
                pad_right = right;
            }
            if !cells.is_empty() {
                l.gaps[close_at] = pad_right;
            }
        }
    }

    /// Lines up the `=` of consecutive one-line statements of one kind:
    /// always for `param` and `const`, and for others (`let`, `truth`,
    /// settings) where the user had lined them up.
    fn equals(&self, lines: &mut [Line]) {
        // The statement's rule, the index of its `=` and that `=`'s column in
        // the text (relative to its line's indentation).
        let stmt_of = |l: &Line| -> Option<(Rule, usize, usize)> {
            let &first = l.toks.first()?;
            let t = &self.toks[first];
            if !t.stmt || t.path.len() < 2 {
                return None;
            }
            let stmt = t.path[t.path.len() - 2];
            let eq = l.toks.iter().position(|&i| {
                let x = &self.toks[i];
                !x.pair && x.text(self.text) == "=" && x.path.last() == Some(&stmt)
            })?;
            let (col, indent) = column(self.text, self.toks[l.toks[eq]].start);
            Some((stmt.0, eq, col - indent))
        };
        let mut k = 0;
        while k < lines.len() {
            let Some((kind, _, col)) = stmt_of(&lines[k]).filter(|_| self.one_line_stmt(lines, k)) else {
                k += 1;
                continue;
            };
            let always = matches!(kind, Rule::param_decl | Rule::const_decl);
            let mut end = k + 1;
            while end < lines.len()
                && !lines[end].blank_before
                && lines[end].indent == lines[k].indent
                && stmt_of(&lines[end]).is_some_and(|s| s.0 == kind && (always || s.2 == col))
                && self.one_line_stmt(lines, end)
            {
                end += 1;
            }
            let widths: Vec<(usize, usize)> = (k..end)
                .filter_map(|j| {
                    let (_, eq, _) = stmt_of(&lines[j])?;
                    Some((eq, lines[j].width_of(self.text, self.toks, 0, eq)))
                })
                .collect();
            let target = widths.iter().map(|w| w.1).max().unwrap_or(0) + 1;
            for (j, (eq, w)) in (k..end).zip(widths) {
                lines[j].gaps[eq] = target - w;
            }
            k = end;
        }
    }

    /// Whether line `k` holds one statement and nothing else.
    fn one_line_stmt(&self, lines: &[Line], k: usize) -> bool {
        let Some(&first) = lines[k].toks.first() else { return false };
        let t = &self.toks[first];
        if t.path.len() < 2 {
            return false;
        }
        let decl = t.path[t.path.len() - 2];
        lines[k].toks.iter().all(|&i| self.toks[i].path.contains(&decl)) && self.whole_on_line(lines, k, decl)
    }

    fn comments(&self, lines: &mut [Line]) {
        let trailing = |l: &Line| l.comment.is_some() && !l.toks.is_empty();
        let mut k = 0;
        while k < lines.len() {
            if !trailing(&lines[k]) {
                k += 1;
                continue;
            }
            let mut end = k + 1;
            while end < lines.len() && trailing(&lines[end]) && !lines[end].blank_before {
                end += 1;
            }
            let at = (k..end)
                .map(|j| lines[j].comment_col.max(lines[j].code_width(self.text, self.toks) + 1))
                .max()
                .unwrap_or(0);
            for l in &mut lines[k..end] {
                l.comment_at = at;
            }
            k = end;
        }
    }
}
