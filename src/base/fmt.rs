//! Number formatting shared by every text output: significant digits and
//! aligned tables.

/// A number in 4 significant digits without trailing zeros.
pub fn short_num(x: f64) -> String {
    g(x, 4)
}

/// `x` with `sig` significant digits, plain or scientific, whichever is
/// shorter; zero and non-finite values spelled out.
pub fn g(x: f64, sig: usize) -> String {
    if x == 0.0 {
        return "0".into();
    }
    if !x.is_finite() {
        return format!("{x}");
    }
    let e = x.abs().log10().floor() as i32;
    if (-4..(sig as i32)).contains(&e) {
        let decimals = (sig as i32 - 1 - e).max(0) as usize;
        trim(&format!("{x:.decimals$}"))
    } else {
        let s = format!("{x:.prec$e}", prec = sig.saturating_sub(1));
        match s.split_once('e') {
            Some((m, ex)) => format!("{}e{ex}", trim(m)),
            None => s,
        }
    }
}

fn trim(s: &str) -> String {
    if s.contains('.') { s.trim_end_matches('0').trim_end_matches('.').to_string() } else { s.to_string() }
}

/// Right-aligned columns (the first left-aligned) under a header.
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
        let mut s = String::new();
        for (k, c) in r.iter().enumerate().take(n) {
            if k == 0 {
                s.push_str(&format!("{c:<width$}", width = w[0]));
            } else {
                s.push_str(&format!("  {c:>width$}", width = w[k]));
            }
        }
        out.push_str(s.trim_end());
        out.push('\n');
    };
    line(header, &mut out);
    for r in rows {
        line(r, &mut out);
    }
    out
}
