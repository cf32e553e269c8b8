//! "did you mean" hints.

/// The candidate closest to `name`, if it is close enough to be a typo.
pub fn closest<'a>(name: &str, candidates: impl IntoIterator<Item = &'a str>) -> Option<&'a str> {
    let mut best: Option<(f64, &str)> = None;
    for c in candidates {
        if c == name {
            continue;
        }
        let d = strsim::damerau_levenshtein(name, c);
        let len = name.chars().count().max(c.chars().count());
        let limit = match len {
            0..=2 => 1,
            3..=5 => 2,
            _ => 3,
        };
        let sim = strsim::jaro_winkler(name, c);
        if d <= limit || (sim > 0.9 && d <= limit + 1) {
            let score = d as f64 - sim;
            if best.is_none_or(|(b, _)| score < b) {
                best = Some((score, c));
            }
        }
    }
    best.map(|(_, c)| c)
}

#[cfg(test)]
mod tests {
    #[test]
    fn finds_typos() {
        let names = ["beta_xz", "beta_yz", "theta0", "K2"];
        assert_eq!(super::closest("beta_zx", names), Some("beta_xz"));
        assert_eq!(super::closest("theta", names), Some("theta0"));
        assert_eq!(super::closest("gravity", names), None);
    }
}
