//! The parser pest generates from `grammar/cal.pest`, its `Rule`s and
//! their readable names, and the keywords of the grammar.

#[derive(pest_derive::Parser)]
#[grammar = "../grammar/cal.pest"]
pub(super) struct CalParser;

/// Parses `text` as `rule`, with pest's error detail (the tokens expected
/// at the farthest failure, which messages such as "expected `=`" read)
/// only where it fails. The detail costs more than half of a parse (the
/// reference model's files load in 25 M instructions without it, 47 M
/// with), and does not change what parses: the text is parsed without it,
/// and a failure again with it, for the same error with its detail. The
/// switch is one for the process (off by default); the lock keeps two
/// failures from turning it off under each other. A parse on another
/// thread meanwhile only runs slower, with the same result.
pub(super) fn parse_rule(rule: Rule, text: &str) -> Result<pest::iterators::Pairs<'_, Rule>, pest::error::Error<Rule>> {
    use pest::Parser as _;
    static DETAIL: std::sync::Mutex<()> = std::sync::Mutex::new(());
    CalParser::parse(rule, text).or_else(|_| {
        let _held = DETAIL.lock().unwrap_or_else(|e| e.into_inner());
        pest::set_error_detail(true);
        let detailed = CalParser::parse(rule, text);
        pest::set_error_detail(false);
        detailed
    })
}

/// Words that start a top-level declaration: parsing resumes at a line that
/// starts with one of them after a syntax error.
pub(super) const ITEM_KEYWORDS: &[&str] = &[
    "model",
    "import",
    "const",
    "param",
    "control",
    "measure",
    "fn",
    "let",
    "schedule",
    "stage",
    "simulate",
    "recording",
    "intervals",
    "correct",
    "export",
];

/// Words that start an item of a stage.
pub(super) const STAGE_KEYWORDS: &[&str] = &[
    "control", "let", "param", "observe", "estimate", "fix", "gauge", "solve", "repeat", "subject", "prior",
    "simulate", "set", "consider", "state", "d/dt", "next",
];

/// The reserved words of `keyword` in the grammar.
pub(super) const RESERVED: &[&str] = &[
    "model",
    "import",
    "const",
    "param",
    "control",
    "measure",
    "fn",
    "let",
    "schedule",
    "stage",
    "simulate",
    "observe",
    "estimate",
    "fix",
    "gauge",
    "solve",
    "repeat",
    "adjust",
    "subject",
    "truth",
    "noise",
    "seed",
    "for",
    "in",
    "and",
    "or",
    "not",
    "dwell",
    "recording",
    "intervals",
    "correct",
    "export",
    "set",
    "state",
];

/// A readable name of what a rule matches ("an expression").
pub(super) fn rule_name(r: Rule) -> &'static str {
    use Rule::*;
    match r {
        EOI => "end of file",
        expr | or_expr | and_expr | not_expr | cmp_expr | sum | product | unary | power | postfix => "an expression",
        quantity | number | signed_number | signed_int => "a number",
        integer => "an integer",
        ident | path | cell_ident => "a name",
        label | label_range => "a label",
        string | string_inner => "a string",
        unit | unit_term | unit_name | unit_sqrt | unit_one => "a unit",
        unit_exp => "an exponent",
        labels => "`[`",
        vector_lit => "`[`",
        index => "`[`",
        paren | paren_cell | call_args => "`(`",
        transpose => "`'`",
        cmp_op => "a comparison",
        add_op => "`+` or `-`",
        mul_op => "`*`, `/`, `.*` or `./`",
        neg_op => "`-`",
        pow_op => "`^`",
        cell | keep_mark => "a schedule value",
        row | row_label => "a row label",
        generator | kw_for => "`for`",
        setting => "a setting `name = value`",
        observe_rhs => "`~`",
        observe_sigma => "`sigma`",
        sigma_auto => "`auto`",
        param_ref => "a parameter",
        fix_item => "a parameter",
        control_def => "`name = value`",
        loop_var => "a loop variable",
        int_range | int_list => "a range `a..b` or a list `[a, b]`",
        show_opt => "`show`",
        prior_opt | prior_stmt => "`prior`",
        consider_stmt => "`consider`",
        prior_for => "`for`",
        bounds_opt | kw_in => "`in`",
        fixed_opt => "`fixed`",
        noise_clause | kw_noise | noise_stmt => "`noise`",
        stage_on => "`on`",
        stage_over => "`over`",
        stage_from => "`from`",
        sched_unit => "`unit`",
        sched_dwell | row_dwell | kw_dwell => "`dwell`",
        fn_expr => "`=`",
        fn_block => "`{`",
        item_entry => "a declaration",
        truth_stmt | kw_truth => "`truth`",
        seed_stmt | kw_seed => "`seed`",
        samples_stmt => "`samples`",
        stream_stmt => "`stream`",
        equivalent_stmt => "`equivalent`",
        kw_model | model_decl => "`model`",
        kw_import | import_decl => "`import`",
        kw_const | const_decl => "`const`",
        kw_param | param_decl => "`param`",
        kw_control | control_decl | control_set => "`control`",
        kw_measure | measure_decl => "`measure`",
        kw_fn | fn_decl => "`fn`",
        kw_let | let_decl => "`let`",
        kw_schedule | schedule_decl => "`schedule`",
        kw_stage | stage_decl => "`stage`",
        kw_simulate | simulate_decl => "`simulate`",
        kw_observe | observe_stmt => "`observe`",
        kw_estimate | estimate_stmt => "`estimate`",
        kw_fix | fix_stmt => "`fix`",
        kw_gauge | gauge_stmt => "`gauge`",
        kw_solve | solve_stmt => "`solve`",
        kw_repeat | repeat_stmt => "`repeat`",
        kw_adjust | adjust_stmt => "`adjust`",
        kw_subject | constraint_stmt => "`subject to`",
        kw_recording | recording_decl => "`recording`",
        kw_intervals | intervals_decl => "`intervals`",
        kw_correct | correct_decl => "`correct`",
        kw_export | export_decl => "`export`",
        kw_set | set_stmt => "`set`",
        kw_state | state_decl => "`state`",
        process_noise => "`noise`",
        dynamics_stmt => "`d/dt` or `next`",
        deriv_kw => "`d/dt`",
        next_kw => "`next`",
        rec_skip => "`skip`",
        rec_columns => "`columns`",
        rec_rate => "`rate`",
        rec_on => "`on SCHEDULE`",
        rec_move => "`move`",
        rec_time => "`time`",
        rec_label => "`label`",
        rec_data => "`data`",
        col_name => "a column name",
        iv_label => "`by label`",
        iv_only => "`only LABEL, ...`",
        iv_file => "`from`",
        iv_detect => "`detect`",
        iv_for => "`for`",
        export_item => "`\"key\" = value`",
        export_expr => "an expression",
        null_lit => "`null`",
        stage_take => "`take`",
        stage_pairs => "`pairs`",
        agg_over => "`in`",
        kw_and => "`and`",
        kw_or => "`or`",
        kw_not => "`not`",
        _ => "a token",
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn reserved_words_match_the_grammar() {
        let grammar = include_str!("../../../grammar/cal.pest");
        let start = grammar.find("keyword    = @{").expect("keyword rule");
        let body = &grammar[start..start + grammar[start..].find('}').expect("end")];
        let mut words: Vec<&str> = body.split('"').skip(1).step_by(2).collect();
        let mut ours = super::RESERVED.to_vec();
        words.sort();
        ours.sort();
        assert_eq!(words, ours);
    }
}
