//! One reader for every table calc reads: stage data files, recordings and
//! interval files.
//!
//! A table is text in rows of fields. Comma-separated tables are parsed by
//! the `csv` crate (RFC 4180: a field whose first character is `"` is
//! quoted and may hold commas, line ends and `""` for a quote; a space
//! before the quote makes the quote part of the text); whitespace-separated
//! ones by the splitter here. Either way a leading UTF-8 byte order mark is
//! dropped, lines may end in CRLF, fields are trimmed, lines that are empty
//! or hold only whitespace are no rows, and with [`Format::comments`] neither
//! are lines whose first non-blank character is `#`. A `.gz` file is
//! decompressed while it is read ([`open`]).
//!
//! The reader streams: it holds one row and the csv crate's buffer, never
//! the file. Every field comes with its byte range in the file (counted
//! after the byte order mark) and every row with its line number, so that a
//! caller can point a diagnostic at them; [`Origin`] reads the file once
//! more, on the error path only, to give the renderer its lines.

use crate::base::source::{FileId, Sources, Span};
use std::io::{self, BufRead, BufReader, Read};
use std::ops::Range;
use std::path::{Path, PathBuf};

/// The UTF-8 byte order mark some tools write first.
const BOM: &[u8] = b"\xef\xbb\xbf";

/// Longest line a table may have (a row of a few hundred numbers is a few
/// kilobytes): past it the input is not a table (`/dev/zero`, a binary
/// file) and reading stops before the line is held.
pub const MAX_LINE: usize = 1 << 20;

/// Most bytes a table may hold, decompressed: a bound on what a small
/// `.gz` file can make calc read.
pub const MAX_BYTES: usize = 4 << 30;

/// Most lines in a row that hold no row: blank lines, and comment lines
/// where the format has comments. A table separates its rows by a blank
/// line at most; a long run of them is what a gzip bomb is made of (1 GB
/// of newlines is a 1 MB `.gz`), and each costs a line's work, so that
/// reading 10^9 of them took more than a minute. Past this many the input
/// is refused at the line that passes the bound, after about a megabyte.
pub const MAX_EMPTY_RUN: usize = 1_000_000;

/// How fields are separated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sep {
    /// Commas, with RFC 4180 quoting.
    Comma,
    /// Runs of whitespace; no quoting.
    Whitespace,
    /// Commas if the first row (after `skip`) holds one, else whitespace.
    Auto,
}

/// The layout of a table file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Format {
    pub sep: Sep,
    /// Lines skipped first, whatever they hold (counted after the byte
    /// order mark; blank lines count).
    pub skip: usize,
    /// Whether a line whose first non-blank character is `#` is a comment.
    pub comments: bool,
}

/// One row: its fields' trimmed values, where each is written, and where
/// the row is. Reused from row to row.
#[derive(Debug, Clone, Default)]
pub struct Row {
    line: usize,
    range: Range<usize>,
    text: String,
    /// (value in `text`, the trimmed field as written in the file).
    cells: Vec<(Range<usize>, Range<usize>)>,
}

impl Row {
    /// 1-based line number of the row's first character.
    pub fn line(&self) -> usize {
        self.line
    }

    /// Byte range of the row in the file, without its line end.
    pub fn range(&self) -> Range<usize> {
        self.range.clone()
    }

    pub fn len(&self) -> usize {
        self.cells.len()
    }

    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }

    /// The trimmed value of field `i` (quotes removed); empty past the end.
    pub fn get(&self, i: usize) -> &str {
        self.cells.get(i).map_or("", |(v, _)| &self.text[v.clone()])
    }

    /// Byte range of field `i` in the file as written, trimmed (with its
    /// quotes, if quoted; empty for an empty field). Past the end, the
    /// row's end.
    pub fn at(&self, i: usize) -> Range<usize> {
        self.cells.get(i).map_or(self.range.end..self.range.end, |(_, a)| a.clone())
    }

    /// Every field's value and byte range (as [`Row::get`], [`Row::at`]).
    pub fn fields(&self) -> impl Iterator<Item = (&str, Range<usize>)> + '_ {
        self.cells.iter().map(|(v, a)| (&self.text[v.clone()], a.clone()))
    }

    fn clear(&mut self, line: usize, range: Range<usize>) {
        self.line = line;
        self.range = range;
        self.text.clear();
        self.cells.clear();
    }

    fn push(&mut self, value: &str, at: Range<usize>) {
        let value = value.trim();
        let start = self.text.len();
        self.text.push_str(value);
        self.cells.push((start..self.text.len(), at));
    }
}

/// Opens a table file, decompressing it if its name ends in `.gz`.
pub fn open(path: &Path) -> io::Result<Box<dyn BufRead + Send>> {
    let file = std::fs::File::open(path)?;
    Ok(if path.extension().is_some_and(|e| e == "gz") {
        Box::new(BufReader::new(flate2::read::GzDecoder::new(file)))
    } else {
        Box::new(BufReader::new(file))
    })
}

fn not_utf8() -> io::Error {
    io::Error::new(io::ErrorKind::InvalidData, "not UTF-8 text")
}

/// A line without its `\n` and the `\r`s before it.
fn body(line: &[u8]) -> &[u8] {
    let mut end = line.len();
    if end > 0 && line[end - 1] == b'\n' {
        end -= 1;
    }
    while end > 0 && line[end - 1] == b'\r' {
        end -= 1;
    }
    &line[..end]
}

fn is_blank(text: &str) -> bool {
    text.trim().is_empty()
}

fn is_comment(text: &str) -> bool {
    text.trim_start().starts_with('#')
}

/// The physical lines of the input, with their offsets and numbers; the
/// byte order mark is dropped from the first.
struct Lines<R> {
    input: R,
    /// Offset of the next line.
    at: usize,
    /// 1-based number of the next line.
    number: usize,
    /// Whether `#` lines hold no row (for [`MAX_EMPTY_RUN`]).
    comments: bool,
    /// Whether runs of empty lines are bounded: reading a table, not
    /// excerpts of one already read.
    bounded: bool,
    /// Lines without a row just read, in a row.
    empty_run: usize,
}

impl<R> Lines<R> {
    fn new(input: R, comments: bool) -> Lines<R> {
        Lines { input, at: 0, number: 1, comments, bounded: true, empty_run: 0 }
    }
}

/// Whether a line (with its line end) holds no row: blank, or a comment
/// where `comments`. Lines that are not UTF-8 are rows (and errors).
fn holds_no_row(line: &[u8], comments: bool) -> bool {
    let b = body(line);
    if b.iter().all(|c| c.is_ascii_whitespace()) {
        return true;
    }
    std::str::from_utf8(b).is_ok_and(|t| is_blank(t) || comments && is_comment(t))
}

impl<R: BufRead> Lines<R> {
    /// Appends the next line (with its `\n`, if it has one) to `buf` and
    /// returns its offset and number.
    fn next(&mut self, buf: &mut Vec<u8>) -> io::Result<Option<(usize, usize)>> {
        let from = buf.len();
        let got = (&mut self.input).take(MAX_LINE as u64 + 1).read_until(b'\n', buf)?;
        if got == 0 {
            return Ok(None);
        }
        if got > MAX_LINE {
            buf.truncate(from);
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                format!("line {} is longer than {} MiB: not a table", self.number, MAX_LINE >> 20),
            ));
        }
        if self.at + got > MAX_BYTES {
            buf.truncate(from);
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                format!("more than {} GiB of text (line {}): not a table calc reads", MAX_BYTES >> 30, self.number),
            ));
        }
        if self.number == 1 && buf[from..].starts_with(BOM) {
            buf.drain(from..from + BOM.len());
        }
        if self.bounded {
            if holds_no_row(&buf[from..], self.comments) {
                self.empty_run += 1;
            } else {
                self.empty_run = 0;
            }
            if self.empty_run > MAX_EMPTY_RUN {
                buf.truncate(from);
                let what = if self.comments { "blank or comment" } else { "blank" };
                return Err(io::Error::new(
                    io::ErrorKind::InvalidData,
                    format!(
                        "lines {} to {} are {what}: more than {MAX_EMPTY_RUN} lines in a row without a row is not a table",
                        self.number - MAX_EMPTY_RUN,
                        self.number
                    ),
                ));
            }
        }
        let at = (self.at, self.number);
        self.at += buf.len() - from;
        self.number += 1;
        Ok(Some(at))
    }
}

/// What the csv crate reads: the lines, each kept until the record it
/// belongs to has been read, so that the reader can find where each field
/// is written. Comment lines are handed over as spaces, which keeps every
/// offset and makes them blank records (the lines are not parsed, so an
/// odd quote in a comment cannot open a quoted field; a line starting with
/// `#` inside a quoted field is blanked too).
struct Feed<R> {
    lines: Lines<R>,
    comments: bool,
    /// Bytes read from `lines` and not yet attributed to a record, from
    /// `kept[head]`; those before `kept[served]` went to the csv crate.
    kept: Vec<u8>,
    head: usize,
    served: usize,
    /// Offset and line number of `kept[head]`.
    head_at: usize,
    head_line: usize,
}

impl<R: BufRead> Read for Feed<R> {
    fn read(&mut self, out: &mut [u8]) -> io::Result<usize> {
        if self.served == self.kept.len() {
            // Drop what is attributed once it is most of the buffer: each
            // byte moves a bounded number of times.
            if self.head > 0 && 2 * self.head >= self.kept.len() {
                self.kept.drain(..self.head);
                self.served -= self.head;
                self.head = 0;
            }
            let from = self.kept.len();
            if self.lines.next(&mut self.kept)?.is_none() {
                return Ok(0);
            }
            if self.comments {
                let line = &mut self.kept[from..];
                let n = body(line).len();
                if std::str::from_utf8(&line[..n]).is_ok_and(is_comment) {
                    line[..n].fill(b' ');
                }
            }
        }
        let n = out.len().min(self.kept.len() - self.served);
        out[..n].copy_from_slice(&self.kept[self.served..self.served + n]);
        self.served += n;
        Ok(n)
    }
}

enum Engine<R> {
    Comma {
        csv: Box<csv::Reader<Feed<R>>>,
        record: csv::ByteRecord,
        /// Offset of the csv crate's first byte.
        base: usize,
        /// Scratch: the fields' ranges in the record's text.
        raw: Vec<Range<usize>>,
    },
    Whitespace {
        lines: Lines<R>,
        buf: Vec<u8>,
        /// The line already in `buf` (read to choose the separator).
        pending: Option<(usize, usize)>,
        comments: bool,
    },
    /// Nothing after the skipped lines.
    Empty,
}

/// A streaming table reader.
pub struct Reader<R> {
    engine: Engine<R>,
    /// Bytes read so far when the table is empty.
    end: usize,
}

impl<R: BufRead> Reader<R> {
    /// Starts reading: drops the byte order mark and the `skip` lines, and
    /// chooses the separator.
    pub fn new(input: R, format: Format) -> io::Result<Reader<R>> {
        let mut lines = Lines::new(input, format.comments);
        let mut buf = Vec::new();
        // Skipped lines are whatever the model says to skip; the bound is
        // on the lines after them.
        lines.bounded = false;
        for _ in 0..format.skip {
            buf.clear();
            if lines.next(&mut buf)?.is_none() {
                break;
            }
        }
        lines.bounded = true;
        // The first line that can be a row.
        let first = loop {
            buf.clear();
            let Some(at) = lines.next(&mut buf)? else { break None };
            let text = std::str::from_utf8(body(&buf)).map_err(|_| not_utf8())?;
            if !(is_blank(text) || format.comments && is_comment(text)) {
                break Some(at);
            }
        };
        let Some((start, line)) = first else {
            let end = lines.at;
            return Ok(Reader { engine: Engine::Empty, end });
        };
        let comma = match format.sep {
            Sep::Comma => true,
            Sep::Whitespace => false,
            Sep::Auto => buf.contains(&b','),
        };
        let engine = if comma {
            let feed = Feed {
                lines,
                comments: format.comments,
                kept: buf,
                head: 0,
                served: 0,
                head_at: start,
                head_line: line,
            };
            let csv = csv::ReaderBuilder::new()
                .has_headers(false)
                .flexible(true)
                .terminator(csv::Terminator::Any(b'\n'))
                .from_reader(feed);
            Engine::Comma { csv: Box::new(csv), record: csv::ByteRecord::new(), base: start, raw: Vec::new() }
        } else {
            Engine::Whitespace { lines, buf, pending: Some((start, line)), comments: format.comments }
        };
        Ok(Reader { engine, end: 0 })
    }

    /// Bytes read so far (after the byte order mark); at the end, the
    /// length of the file.
    pub fn bytes_read(&self) -> usize {
        match &self.engine {
            Engine::Comma { csv, .. } => csv.get_ref().lines.at,
            Engine::Whitespace { lines, .. } => lines.at,
            Engine::Empty => self.end,
        }
    }

    /// Reads the next row into `row`; `false` at the end.
    pub fn next_row(&mut self, row: &mut Row) -> io::Result<bool> {
        match &mut self.engine {
            Engine::Empty => Ok(false),
            Engine::Whitespace { lines, buf, pending, comments } => loop {
                let (start, line) = match pending.take() {
                    Some(at) => at,
                    None => {
                        buf.clear();
                        match lines.next(buf)? {
                            Some(at) => at,
                            None => return Ok(false),
                        }
                    }
                };
                let text = std::str::from_utf8(body(buf)).map_err(|_| not_utf8())?;
                if is_blank(text) || (*comments && is_comment(text)) {
                    continue;
                }
                row.clear(line, start..start + text.len());
                let mut field: Option<usize> = None;
                for (i, c) in text.char_indices() {
                    match (field, c.is_whitespace()) {
                        (None, false) => field = Some(i),
                        (Some(f), true) => {
                            row.push(&text[f..i], start + f..start + i);
                            field = None;
                        }
                        _ => {}
                    }
                }
                if let Some(f) = field {
                    row.push(&text[f..], start + f..start + text.len());
                }
                return Ok(true);
            },
            Engine::Comma { csv, record, base, raw } => loop {
                let more = csv.read_byte_record(record).map_err(io::Error::from)?;
                let end = *base + csv.position().byte() as usize;
                let feed = csv.get_mut();
                let n = end.saturating_sub(feed.head_at).min(feed.kept.len() - feed.head);
                let region = &feed.kept[feed.head..feed.head + n];
                // The csv crate skips empty lines before a record.
                let lead = region.iter().take_while(|b| **b == b'\n').count();
                let line = feed.head_line + lead;
                let start = feed.head_at + lead;
                let newlines = region.iter().filter(|b| **b == b'\n').count();
                let keep = match std::str::from_utf8(body(&region[lead..])) {
                    Err(_) => Err(not_utf8()),
                    Ok(text) if more && !is_blank(text) => {
                        row.clear(line, start..start + text.len());
                        fill(row, record, raw, text, start).map(|_| true)
                    }
                    Ok(_) => Ok(false),
                };
                feed.head += n;
                feed.head_at += n;
                feed.head_line += newlines;
                if !more {
                    return Ok(false);
                }
                if keep? {
                    return Ok(true);
                }
            },
        }
    }
}

/// The fields of `record` into `row`, each located in `text` (the record
/// as written, from byte `start` of the file).
fn fill(
    row: &mut Row,
    record: &csv::ByteRecord,
    raw: &mut Vec<Range<usize>>,
    text: &str,
    start: usize,
) -> io::Result<()> {
    raw_fields(text, raw);
    for (i, value) in record.iter().enumerate() {
        let value = std::str::from_utf8(value).map_err(|_| not_utf8())?;
        let at = match raw.get(i) {
            Some(r) if raw.len() == record.len() => trimmed(text, r.clone()),
            // Not expected: `raw_fields` follows the csv crate's rules.
            // Point at the whole row then.
            _ => 0..text.len(),
        };
        row.push(value, start + at.start..start + at.end);
    }
    Ok(())
}

/// `r` within `text` without the whitespace at either end.
fn trimmed(text: &str, r: Range<usize>) -> Range<usize> {
    let s = &text[r.clone()];
    let lead = s.len() - s.trim_start().len();
    let t = s.trim().len();
    r.start + lead..r.start + lead + t
}

/// The byte ranges of the fields of one comma-separated record, as the
/// csv crate splits it (a quote opens a quoted field only as its first
/// byte; `""` inside is a quote; text after the closing quote belongs to
/// the field).
fn raw_fields(text: &str, out: &mut Vec<Range<usize>>) {
    #[derive(Clone, Copy, PartialEq)]
    enum S {
        Start,
        Plain,
        Quoted,
        /// A quote inside a quoted field: its end, or the first of `""`.
        Quote,
    }
    out.clear();
    let mut start = 0;
    let mut s = S::Start;
    for (i, b) in text.bytes().enumerate() {
        s = match (s, b) {
            (S::Quoted, b'"') => S::Quote,
            (S::Quoted, _) => S::Quoted,
            (_, b',') => {
                out.push(start..i);
                start = i + 1;
                S::Start
            }
            (S::Start, b'"') | (S::Quote, b'"') => S::Quoted,
            _ => S::Plain,
        };
    }
    out.push(start..text.len());
}

/// Files up to this many bytes are shown whole in diagnostics; of a
/// larger one only the lines around each span are read again.
const WHOLE: usize = 1 << 20;

/// Lines shown before and after a span of a large file, and most lines of
/// one excerpt.
const CONTEXT: usize = 2;
const MAX_EXCERPT_LINES: usize = 200;

/// A table's file, for the spans of its diagnostics. The file is read once
/// more when the first span is asked for (decompressed, without its byte
/// order mark): a small file is added to the [`Sources`] whole, a large one
/// as excerpts of the lines around each span, so that an error at the end
/// of a 300-million-line file costs a pass over it, not its text in memory.
/// A table that reads without error is never held.
#[derive(Debug, Clone)]
pub struct Origin {
    path: PathBuf,
    /// The whole text, once in the sources.
    id: Option<FileId>,
    /// Excerpts of a large file: the bytes of the file each holds.
    windows: Vec<(Range<usize>, FileId)>,
    /// Bytes before the table's text in the source (a byte order mark
    /// still in a text given whole).
    shift: usize,
}

impl Origin {
    /// A file read from `path`.
    pub fn file(path: &Path) -> Origin {
        Origin { path: path.to_path_buf(), id: None, windows: Vec::new(), shift: 0 }
    }

    /// A text already in `sources`.
    pub fn loaded(sources: &Sources, id: FileId) -> Origin {
        let f = sources.get(id);
        let shift = if f.is_some_and(|f| f.text.as_bytes().starts_with(BOM)) { BOM.len() } else { 0 };
        Origin { path: f.map(|f| f.path.clone()).unwrap_or_default(), id: Some(id), windows: Vec::new(), shift }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The span of bytes `range` of the table (as [`Row`] gives them).
    pub fn span(&mut self, sources: &mut Sources, range: Range<usize>) -> Span {
        if let Some(id) = self.id {
            return Span::new(id, range.start + self.shift, range.end + self.shift);
        }
        let inside = |w: &Range<usize>| w.start <= range.start && range.start <= w.end;
        if let Some((w, id)) = self.windows.iter().find(|(w, _)| inside(w)) {
            return Span::new(*id, range.start - w.start, range.end.min(w.end) - w.start);
        }
        let name = self.path.display().to_string();
        // The file was read a moment ago; if it cannot be read now, the
        // diagnostic still has its message.
        match excerpt(&self.path, &range) {
            Ok(Excerpt::Whole(text)) => {
                let id = sources.add(self.path.clone(), name, text);
                self.id = Some(id);
                Span::new(id, range.start, range.end)
            }
            Ok(Excerpt::Lines { text, at, first_line }) => {
                let w = at..at + text.len();
                let id = sources.add_excerpt(self.path.clone(), name, text, first_line);
                let span = Span::new(id, range.start.saturating_sub(at), range.end.clamp(range.start, w.end) - at);
                self.windows.push((w, id));
                span
            }
            Err(_) => {
                let id = sources.add(self.path.clone(), name, String::new());
                self.id = Some(id);
                Span::new(id, 0, 0)
            }
        }
    }
}

enum Excerpt {
    Whole(String),
    /// Whole lines from the 0-based line `first_line`, which starts at byte
    /// `at` of the table.
    Lines {
        text: String,
        at: usize,
        first_line: usize,
    },
}

/// The text to show for bytes `range` of a table file.
fn excerpt(path: &Path, range: &Range<usize>) -> io::Result<Excerpt> {
    let mut head = Vec::new();
    open(path)?.take(WHOLE as u64 + 1).read_to_end(&mut head)?;
    if head.len() <= WHOLE {
        let bytes = head.strip_prefix(BOM).unwrap_or(&head);
        return Ok(Excerpt::Whole(String::from_utf8_lossy(bytes).into_owned()));
    }
    let mut lines = Lines::new(open(path)?, false);
    lines.bounded = false;
    let mut kept: std::collections::VecDeque<(usize, usize, Vec<u8>)> = std::collections::VecDeque::new();
    let mut after = 0;
    loop {
        let mut buf = Vec::new();
        let Some((at, number)) = lines.next(&mut buf)? else { break };
        let before = at + buf.len() <= range.start;
        if !before && at >= range.end.max(range.start + 1) {
            after += 1;
        }
        kept.push_back((at, number, buf));
        if before && kept.len() > CONTEXT {
            kept.pop_front();
        }
        if after > CONTEXT || kept.len() >= MAX_EXCERPT_LINES {
            break;
        }
    }
    let (at, number) = kept.front().map_or((0, 1), |(a, n, _)| (*a, *n));
    let bytes: Vec<u8> = kept.into_iter().flat_map(|(_, _, b)| b).collect();
    Ok(Excerpt::Lines { text: String::from_utf8_lossy(&bytes).into_owned(), at, first_line: number - 1 })
}

/// The whole text of a table file as the reader sees it: decompressed,
/// without the byte order mark (invalid UTF-8 replaced).
pub fn read_text(path: &Path) -> io::Result<String> {
    let mut bytes = Vec::new();
    open(path)?.read_to_end(&mut bytes)?;
    let bytes = bytes.strip_prefix(BOM).unwrap_or(&bytes);
    Ok(String::from_utf8_lossy(bytes).into_owned())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// (line, range, fields) of a row.
    type Got = (usize, Range<usize>, Vec<(String, Range<usize>)>);

    fn rows(text: &str, format: Format) -> Vec<Got> {
        let mut r = Reader::new(text.as_bytes(), format).expect("reads");
        let mut row = Row::default();
        let mut out = Vec::new();
        while r.next_row(&mut row).expect("reads") {
            out.push((row.line(), row.range(), row.fields().map(|(v, a)| (v.to_string(), a)).collect()));
        }
        out
    }

    const CSV: Format = Format { sep: Sep::Comma, skip: 0, comments: true };
    const AUTO: Format = Format { sep: Sep::Auto, skip: 0, comments: false };

    /// Every field's range, read back from the text, is the field as
    /// written: the reader and the text agree byte for byte.
    fn check_ranges(text: &str, format: Format) {
        let t = text.strip_prefix('\u{feff}').unwrap_or(text);
        for (line, range, fields) in rows(text, format) {
            let l = t[..range.start].matches('\n').count() + 1;
            assert_eq!(line, l, "line of {:?}", &t[range.clone()]);
            for (v, a) in fields {
                // The field as written is the value, or parsed on its own
                // gives it (a quoted field).
                let written = &t[a];
                if written == v {
                    continue;
                }
                let mut one = csv::ReaderBuilder::new().has_headers(false).from_reader(written.as_bytes());
                let mut rec = csv::StringRecord::new();
                let alone = if one.read_record(&mut rec).unwrap() { rec.get(0).unwrap_or("").trim() } else { "" };
                assert_eq!(alone, v, "{written:?}");
            }
        }
    }

    #[test]
    fn comma_rows_with_positions() {
        // "a, b" is 4 bytes: `b` at byte 3; the second line starts at 5.
        let got = rows("a, b\n1,2\n", CSV);
        assert_eq!(
            got,
            vec![
                (1, 0..4, vec![("a".into(), 0..1), ("b".into(), 3..4)]),
                (2, 5..8, vec![("1".into(), 5..6), ("2".into(), 7..8)]),
            ]
        );
    }

    #[test]
    fn bom_is_dropped_and_offsets_start_after_it() {
        // The BOM is 3 bytes (EF BB BF); offsets count from the byte after it.
        let got = rows("\u{feff}t,x\n0,1\n", CSV);
        assert_eq!(got[0].2[0], ("t".into(), 0..1));
        assert_eq!(got[1], (2, 4..7, vec![("0".into(), 4..5), ("1".into(), 6..7)]));
        let ws = rows("\u{feff}t x\n0 1\n", AUTO);
        assert_eq!(ws[0].2[0], ("t".into(), 0..1));
        assert_eq!(ws[1].2[1], ("1".into(), 6..7));
        // A BOM-only file has no rows.
        assert!(rows("\u{feff}", CSV).is_empty());
        assert!(rows("\u{feff}\n", AUTO).is_empty());
    }

    #[test]
    fn quoted_fields_are_unquoted_and_located_with_their_quotes() {
        // `"acc x"` spans bytes 2..9; `"1,5"` holds a comma and is one field.
        let got = rows("t,\"acc x\"\n\"0\",\"1,5\"\n\"say \"\"hi\"\"\",2\n", CSV);
        assert_eq!(got[0].2, vec![("t".into(), 0..1), ("acc x".into(), 2..9)]);
        assert_eq!(got[1].2, vec![("0".into(), 10..13), ("1,5".into(), 14..19)]);
        assert_eq!(got[2].2[0].0, "say \"hi\"");
        // A quoted field may hold a line end: one row of two lines, and the
        // next row is on line 3.
        let got = rows("\"a\nb\",c\nd,e\n", CSV);
        assert_eq!(got[0].2[0].0, "a\nb");
        assert_eq!(got[1].0, 3);
        check_ranges("t,\"acc x\"\n\"0\",\"1,5\"\n\"say \"\"hi\"\"\",2\n", CSV);
    }

    #[test]
    fn crlf_line_ends() {
        let got = rows("a,b\r\n1,\"2\"\r\n\r\n3,4", CSV);
        assert_eq!(got.len(), 3);
        // "a,b\r\n" is 5 bytes: row 2 starts at 5, its range stops before \r.
        assert_eq!(got[1], (2, 5..10, vec![("1".into(), 5..6), ("2".into(), 7..10)]));
        // The blank CRLF line 3 is skipped; row `3,4` is line 4 at byte 14.
        assert_eq!(got[2].0, 4);
        assert_eq!(got[2].2[0], ("3".into(), 14..15));
        let ws = rows("1 2\r\n3 4\r\n", AUTO);
        assert_eq!(ws[1].2, vec![("3".into(), 5..6), ("4".into(), 7..8)]);
    }

    #[test]
    fn comments_blank_lines_and_skip() {
        let text = "# head, \"unbalanced\n\n  # indented, \"too\nx,y\n   \n1,2\n";
        let got = rows(text, CSV);
        assert_eq!(got.iter().map(|r| r.0).collect::<Vec<_>>(), vec![4, 6]);
        check_ranges(text, CSV);
        // Without comments, `#` lines are rows.
        assert_eq!(rows("# a\n1\n", AUTO).len(), 2);
        // `skip` drops lines whatever they hold, blank ones too; the
        // separator is chosen on the first row after them.
        let f = Format { sep: Sep::Auto, skip: 2, comments: false };
        let got = rows("Fs,100\n\n\n1 2\n", f);
        assert_eq!(got, vec![(4, 9..12, vec![("1".into(), 9..10), ("2".into(), 11..12)])]);
        // Only skipped lines: no rows, and all 8 bytes read.
        let r = Reader::new("Fs,100\n\n".as_bytes(), f).unwrap();
        assert_eq!(r.bytes_read(), 8);
    }

    #[test]
    fn whitespace_fields_keep_their_offsets() {
        // Unicode whitespace separates too (U+2003 is 3 bytes).
        let got = rows("  1.5\t-2\u{2003}x\n", AUTO);
        assert_eq!(got[0].2, vec![("1.5".into(), 2..5), ("-2".into(), 6..8), ("x".into(), 11..12)]);
    }

    #[test]
    fn fields_follow_the_csv_crate() {
        // Odd quoting: the scanner's ranges must match csv's fields.
        for text in ["a\"b,c\n", "\"a\"b,c\n", " \"a,b\",c\n", "\"\",,\n", ",\n", "\"unclosed,a\n", "x,\"\"\"\"\n"] {
            let mut r = Reader::new(text.as_bytes(), CSV).unwrap();
            let mut row = Row::default();
            while r.next_row(&mut row).unwrap() {
                let mut raw = Vec::new();
                let t = &text[row.range()];
                raw_fields(t, &mut raw);
                assert_eq!(raw.len(), row.len(), "{text:?}");
            }
            check_ranges(text, CSV);
        }
    }

    #[test]
    fn a_large_table_streams_and_locates_its_rows() {
        // 200 000 rows of "k,2k\n": row k (from 0) is on line k + 2 (after
        // the header) and starts after the header's 4 bytes and the rows
        // before it, each `len(k) + 1 + len(2k) + 1` bytes.
        let n = 200_000;
        let mut text = String::from("k,v\n");
        for k in 0..n {
            text.push_str(&format!("{k},{}\n", 2 * k));
        }
        let mut r = Reader::new(text.as_bytes(), CSV).unwrap();
        let mut row = Row::default();
        let mut offset = 4;
        let mut count = 0;
        assert!(r.next_row(&mut row).unwrap());
        while r.next_row(&mut row).unwrap() {
            let k = count;
            assert_eq!(row.line(), k + 2);
            assert_eq!(row.at(0).start, offset);
            assert_eq!(row.get(1), (2 * k).to_string());
            offset += k.to_string().len() + (2 * k).to_string().len() + 2;
            count += 1;
        }
        assert_eq!(count, n);
        assert_eq!(r.bytes_read(), text.len());
    }

    #[test]
    fn a_run_of_lines_without_rows_is_bounded() {
        // Rows separated by MAX_EMPTY_RUN blank lines read; one more blank
        // line is an error naming the run, in both engines. Comment lines
        // count as blank where the format has comments.
        let gap = "\n".repeat(MAX_EMPTY_RUN);
        for f in [CSV, AUTO] {
            let ok = format!("a,b\n{gap}1,2\n");
            assert_eq!(rows(&ok, f).len(), 2);
            let bad = format!("a,b\n{gap}\n1,2\n");
            let e = Reader::new(bad.as_bytes(), f).and_then(|mut r| {
                let mut row = Row::default();
                while r.next_row(&mut row)? {}
                Ok(())
            });
            let msg = e.expect_err("too many blank lines").to_string();
            assert!(msg.contains("lines 2 to 1000002 are blank"), "{msg}");
        }
        let comments = format!("a,b\n{}1,2\n", "# c\n".repeat(MAX_EMPTY_RUN + 1));
        let e = Reader::new(comments.as_bytes(), CSV).and_then(|mut r| {
            let mut row = Row::default();
            while r.next_row(&mut row)? {}
            Ok(())
        });
        assert!(e.expect_err("too many comments").to_string().contains("blank or comment"));
        // Before the first row, and after the skipped lines.
        let lead = format!("{}1 2\n", "\n".repeat(MAX_EMPTY_RUN + 1));
        assert!(Reader::new(lead.as_bytes(), AUTO).is_err());
        let f = Format { sep: Sep::Auto, skip: 10, comments: false };
        let skipped = format!("{}1 2\n", "\n".repeat(MAX_EMPTY_RUN + 10));
        assert_eq!(rows(&skipped, f).len(), 1);
    }

    #[test]
    fn invalid_utf8_is_an_error() {
        let e = Reader::new(&b"a,b\n\xff,1\n"[..], CSV).and_then(|mut r| {
            let mut row = Row::default();
            while r.next_row(&mut row)? {}
            Ok(())
        });
        assert_eq!(e.unwrap_err().kind(), io::ErrorKind::InvalidData);
    }
}
