//! The editor support in `editors/` agrees with the language: the TextMate
//! grammar highlights exactly the grammar's keywords and units, and the VS
//! Code manifest names files that exist.

mod common;

use serde_json::Value;
use std::collections::BTreeSet;

fn read(rel: &str) -> String {
    std::fs::read_to_string(common::path(rel)).unwrap_or_else(|e| panic!("{rel}: {e}"))
}

fn json(rel: &str) -> Value {
    serde_json::from_str(&read(rel)).unwrap_or_else(|e| panic!("{rel} is not JSON: {e}"))
}

/// Word-like string literals of `grammar/cal.pest` (`"show"`, `"on"`,
/// keywords), by the rule they are written in; comments left out.
fn grammar_words() -> Vec<(String, String)> {
    let mut out = Vec::new();
    let mut rule = String::new();
    for line in read("grammar/cal.pest").lines() {
        let code = line.split("//").next().unwrap_or("");
        if let Some((name, _)) = code.split_once('=')
            && !name.trim().is_empty()
            && name.trim().chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
            && !code.starts_with(' ')
        {
            rule = name.trim().to_string();
        }
        for (k, piece) in code.split('"').enumerate() {
            let word = piece.chars().next().is_some_and(|c| c.is_ascii_alphabetic())
                && piece.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
            if k % 2 == 1 && word {
                out.push((rule.clone(), piece.to_string()));
            }
        }
    }
    out
}

/// The words of every `\b(?:a|b|c)\b` alternation in `patterns`.
fn alternations(patterns: &Value) -> Vec<BTreeSet<String>> {
    let mut out = Vec::new();
    for p in patterns.as_array().expect("patterns") {
        let m = p["match"].as_str().unwrap_or("");
        let mut rest = m;
        while let Some(i) = rest.find("(?:") {
            let group = &rest[i + 3..];
            let end = group.find(')').expect("closed group");
            let words: BTreeSet<String> = group[..end].split('|').map(str::to_string).collect();
            if words.iter().all(|w| w.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') && !w.is_empty()) {
                out.push(words);
            }
            rest = &group[end..];
        }
    }
    out
}

fn diff(a: &BTreeSet<String>, b: &BTreeSet<String>) -> String {
    format!(
        "only in the grammar: {:?}; only in the TextMate grammar: {:?}",
        a.difference(b).collect::<Vec<_>>(),
        b.difference(a).collect::<Vec<_>>()
    )
}

const TM: &str = "editors/vscode/syntaxes/cal.tmLanguage.json";

#[test]
fn textmate_keywords_are_the_grammars() {
    // Units and numbers have scopes of their own: `sqrt(` and the `e` of an
    // exponent are not keywords.
    let grammar: BTreeSet<String> = grammar_words()
        .into_iter()
        .filter(|(rule, _)| !["unit_name", "unit_sqrt", "number"].contains(&rule.as_str()))
        .map(|(_, w)| w)
        .collect();
    assert!(grammar.contains("param") && grammar.contains("show") && grammar.contains("equivalent"));
    let tm = json(TM);
    let sets = alternations(&tm["repository"]["keywords"]["patterns"]);
    assert!(!sets.is_empty(), "no keyword alternations in {TM}");
    let ours: BTreeSet<String> = sets.into_iter().flatten().collect();
    assert!(grammar == ours, "keywords differ: {}", diff(&grammar, &ours));
}

#[test]
fn textmate_units_are_the_grammars() {
    let grammar: BTreeSet<String> =
        grammar_words().into_iter().filter(|(rule, _)| rule == "unit_name").map(|(_, w)| w).collect();
    assert!(grammar.contains("arcsec") && grammar.contains("s"));
    let tm = json(TM);
    let sets = alternations(&tm["repository"]["units"]["patterns"]);
    assert!(!sets.is_empty());
    for s in sets {
        assert!(s == grammar, "units differ: {}", diff(&grammar, &s));
    }
}

#[test]
fn the_vscode_manifest_names_what_exists() {
    let pkg = json("editors/vscode/package.json");
    let lang = &pkg["contributes"]["languages"][0];
    assert_eq!(lang["id"], "cal");
    assert_eq!(lang["extensions"], serde_json::json!([".cal"]));
    let config = json(&format!("editors/vscode/{}", lang["configuration"].as_str().unwrap()));
    assert_eq!(config["comments"]["lineComment"], "#");
    let grammar = &pkg["contributes"]["grammars"][0];
    assert_eq!(grammar["language"], "cal");
    let tm = json(&format!("editors/vscode/{}", grammar["path"].as_str().unwrap()));
    assert_eq!(grammar["scopeName"], tm["scopeName"]);
    assert!(pkg["dependencies"]["vscode-languageclient"].is_string());
    let main = read(&format!("editors/vscode/{}", pkg["main"].as_str().unwrap()));
    assert!(main.contains("vscode-languageclient/node") && main.contains("[\"lsp\"]"), "{main}");
}
