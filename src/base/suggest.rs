//! "did you mean" hints.

//!
//! A hint compares a name with every candidate, so a file with thousands of
//! unknown names among thousands of declarations would take quadratic time
//! (issue 14: 5,000 errors took 47 s). The comparisons are budgeted per
//! check ([`BUDGET`], reset by [`reset_budget`] when a model is loaded):
//! once it is spent, errors come without hints, and every error is still
//! reported.

use std::cell::Cell;

/// Candidate comparisons one check may spend on hints: a few hundred
/// unknown names among thousands of declarations, well under a second.
pub const BUDGET: u64 = 2_000_000;

thread_local! {
    static SPENT: Cell<u64> = const { Cell::new(0) };
}

/// Starts a new budget (the loader calls this before checking a model).
pub fn reset_budget() {
    SPENT.with(|s| s.set(0));
}

/// Whether hints are still searched for: callers skip building their
/// candidate lists once this is false.
pub fn searching() -> bool {
    SPENT.with(|s| s.get() < BUDGET)
}

/// The candidate closest to `name`, if it is close enough to be a typo
/// (none once the budget is spent).
pub fn closest<'a>(name: &str, candidates: impl IntoIterator<Item = &'a str>) -> Option<&'a str> {
    let mut best: Option<(f64, &str)> = None;
    let name_len = name.chars().count();
    for c in candidates {
        if c == name {
            continue;
        }
        if !SPENT.with(|s| {
            let n = s.get();
            s.set(n + 1);
            n < BUDGET
        }) {
            return None;
        }
        // Edits cannot close a gap in length wider than the largest limit
        // below (3, plus one for a Jaro-Winkler near match).
        if c.chars().count().abs_diff(name_len) > 4 {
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

    #[test]
    fn hints_stop_once_the_budget_is_spent() {
        super::reset_budget();
        let names: Vec<String> = (0..1000).map(|i| format!("c{i}")).collect();
        let mut found = 0u64;
        // 1000 candidates per search: the budget covers BUDGET / 1000 searches.
        for _ in 0..(super::BUDGET / 1000 + 10) {
            if super::closest("c1x", names.iter().map(String::as_str)).is_some() {
                found += 1;
            }
        }
        assert_eq!(found, super::BUDGET / 1000);
        assert!(!super::searching());
        super::reset_budget();
        assert!(super::searching());
        assert_eq!(super::closest("c1x", names.iter().map(String::as_str)), Some("c1"));
    }
}
