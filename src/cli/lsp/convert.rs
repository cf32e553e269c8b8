//! Between calc's byte spans and the protocol's positions (lines and UTF-16
//! columns), and between file paths and `file:` URIs.

use calc::base::source::{SourceFile, Sources, Span};
use lsp_types::{Location, Position, Range, Uri};
use std::path::{Path, PathBuf};
use std::str::FromStr;

/// Byte offsets to positions and back in one text. Lines end at `\n`
/// (the loader has turned a lone `\r` into one; the `\r` of `\r\n` ends
/// the line's text).
pub struct LineIndex<'t> {
    text: &'t str,
    starts: Vec<usize>,
}

impl<'t> LineIndex<'t> {
    pub fn new(text: &'t str) -> LineIndex<'t> {
        let mut starts = vec![0];
        starts.extend(text.match_indices('\n').map(|(i, _)| i + 1));
        LineIndex { text, starts }
    }

    pub fn position(&self, offset: usize) -> Position {
        let offset = offset.min(self.text.len());
        let line = self.starts.partition_point(|&s| s <= offset) - 1;
        let start = self.starts[line];
        let col: usize = self.text.get(start..offset).map_or(0, |s| s.chars().map(char::len_utf16).sum());
        Position { line: line as u32, character: col as u32 }
    }

    /// The byte offset of a position; a column past the end of its line
    /// is the line's end, a line past the end of the text the text's end.
    pub fn offset(&self, p: Position) -> usize {
        let Some(&start) = self.starts.get(p.line as usize) else { return self.text.len() };
        let end = self.starts.get(p.line as usize + 1).map_or(self.text.len(), |e| e - 1);
        let mut units = 0usize;
        for (i, c) in self.text[start..end].char_indices() {
            if units >= p.character as usize {
                return start + i;
            }
            units += c.len_utf16();
        }
        end
    }

    pub fn range(&self, start: usize, end: usize) -> Range {
        Range { start: self.position(start), end: self.position(end) }
    }

    /// The whole text.
    pub fn all(&self) -> Range {
        self.range(0, self.text.len())
    }
}

/// The range of a span in its file.
pub fn range(file: &SourceFile, span: Span) -> Range {
    LineIndex::new(&file.text).range(span.start as usize, span.end as usize)
}

/// Where a span is, as a location an editor can open.
pub fn location(sources: &Sources, span: Span) -> Option<Location> {
    let f = sources.get(span.file)?;
    Some(Location { uri: uri_of(&f.path)?, range: range(f, span) })
}

/// The path of a `file:` URI (percent-decoded); `None` for other schemes.
pub fn path_of(uri: &Uri) -> Option<PathBuf> {
    let rest = uri.as_str().strip_prefix("file://")?;
    // `file://host/path`: only the local host is ours.
    let path = if rest.starts_with('/') { rest } else { rest.strip_prefix("localhost")? };
    let bytes = path.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        let hex = |b: u8| (b as char).to_digit(16);
        match (bytes[i], bytes.get(i + 1).copied().and_then(hex), bytes.get(i + 2).copied().and_then(hex)) {
            (b'%', Some(h), Some(l)) => {
                out.push((h * 16 + l) as u8);
                i += 3;
            }
            (b, _, _) => {
                out.push(b);
                i += 1;
            }
        }
    }
    Some(PathBuf::from(String::from_utf8(out).ok()?))
}

/// The `file:` URI of an absolute path.
pub fn uri_of(path: &Path) -> Option<Uri> {
    let mut s = String::from("file://");
    for b in path.to_str()?.bytes() {
        if b.is_ascii_alphanumeric() || b"/-._~".contains(&b) {
            s.push(b as char);
        } else {
            s.push_str(&format!("%{b:02X}"));
        }
    }
    Uri::from_str(&s).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn columns_count_utf16_units() {
        let text = "ab\n\u{e9}\u{1D11E}x\r\nz";
        let ix = LineIndex::new(text);
        let x = text.find('x').unwrap();
        assert_eq!(ix.position(x), Position { line: 1, character: 3 });
        assert_eq!(ix.offset(Position { line: 1, character: 3 }), x);
        assert_eq!(ix.offset(Position { line: 1, character: 99 }), text.find('\n').unwrap() + 1 + 8);
        assert_eq!(ix.offset(Position { line: 7, character: 0 }), text.len());
        assert_eq!(ix.position(text.len()), Position { line: 2, character: 1 });
    }

    #[test]
    fn paths_and_uris_round_trip() {
        let p = Path::new("/tmp/a b/ü#.cal");
        let u = uri_of(p).unwrap();
        assert_eq!(u.as_str(), "file:///tmp/a%20b/%C3%BC%23.cal");
        assert_eq!(path_of(&u).unwrap(), p);
        assert_eq!(path_of(&Uri::from_str("untitled:1").unwrap()), None);
    }
}
