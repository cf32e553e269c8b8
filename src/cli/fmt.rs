//! Number formatting for tables.

/// `x` with `sig` significant digits, in plain or scientific notation,
/// whichever is shorter; tiny values print as 0.
pub fn g(x: f64, sig: usize) -> String {
    if x == 0.0 || !x.is_finite() {
        return if x.is_nan() {
            "nan".into()
        } else if x.is_infinite() {
            format!("{x}")
        } else {
            "0".into()
        };
    }
    let e = x.abs().log10().floor() as i32;
    if (-4..(sig as i32)).contains(&e) {
        let decimals = (sig as i32 - 1 - e).max(0) as usize;
        let s = format!("{x:.decimals$}");
        trim(&s)
    } else {
        let s = format!("{x:.prec$e}", prec = sig.saturating_sub(1));
        match s.split_once('e') {
            Some((m, ex)) => format!("{}e{ex}", trim(m)),
            None => s,
        }
    }
}

fn trim(s: &str) -> String {
    if s.contains('.') {
        let t = s.trim_end_matches('0');
        t.trim_end_matches('.').to_string()
    } else {
        s.to_string()
    }
}

/// Right-aligned table with a header row.
pub fn table(header: &[String], rows: &[Vec<String>]) -> String {
    let n = header.len();
    let mut w = vec![0; n];
    for r in std::iter::once(header).chain(rows.iter().map(|r| r.as_slice())) {
        for (k, c) in r.iter().enumerate().take(n) {
            w[k] = w[k].max(c.chars().count());
        }
    }
    let mut out = String::new();
    let line = |r: &[String], out: &mut String| {
        for (k, c) in r.iter().enumerate().take(n) {
            if k == 0 {
                out.push_str(&format!("{c:<width$}", width = w[0]));
            } else {
                out.push_str(&format!("  {c:>width$}", width = w[k]));
            }
        }
        out.push('\n');
    };
    line(header, &mut out);
    for r in rows {
        line(r, &mut out);
    }
    out
}
