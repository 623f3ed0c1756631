//! A job's spec stored in parts (the `job_spec_parts` table): written once
//! with the job, read when a process makes its plan.
//!
//! A spec may be tens of megabytes (an analysis of a million points), and
//! every statement that carries a value whole copies it several times: the
//! bound parameter (sqlx copies a `&str`), SQLite's own copy of it, the
//! record it builds, and on the way back the row's value and its decoding.
//! Cut into parts of at most [`PART_BYTES`] (at UTF-8 boundaries, so that
//! each is text), no statement carries more than a part, and a spec costs
//! its own size and a part, however large it is. A spec of one part (all
//! but the largest) comes back with the claim that needs it, in the same
//! statement; a longer one is read part by part when the plan is made.

/// The largest part of a spec, in bytes (a part may be up to three bytes
/// shorter, to end on a character).
pub(crate) const PART_BYTES: usize = 1 << 20;

/// The parts of `spec`, in order: at most [`PART_BYTES`] each, ending on
/// character boundaries; one (empty) part for an empty spec.
pub(crate) fn parts(spec: &str) -> Vec<&str> {
    let mut parts = Vec::with_capacity(spec.len() / PART_BYTES + 1);
    let mut rest = spec;
    while rest.len() > PART_BYTES {
        let mut end = PART_BYTES;
        while !rest.is_char_boundary(end) {
            end -= 1;
        }
        let (part, tail) = rest.split_at(end);
        parts.push(part);
        rest = tail;
    }
    parts.push(rest);
    parts
}

/// One part of one job's spec, as it is inserted.
#[derive(Debug, Clone, Copy)]
pub(crate) struct SpecPart<'a> {
    pub job_id: &'a str,
    pub part: i64,
    pub chunk: &'a str,
}

/// The parts of several jobs' specs in groups of at most [`PART_BYTES`]
/// together (a group of one part may reach it alone): one statement per
/// group binds at most a part's worth of text, and a batch of small specs
/// still goes in one statement.
pub(crate) fn groups<'a>(
    specs: impl IntoIterator<Item = (&'a str, &'a str)>,
) -> Vec<Vec<SpecPart<'a>>> {
    let mut groups: Vec<Vec<SpecPart<'a>>> = Vec::new();
    let mut bytes = 0;
    for (job_id, spec) in specs {
        for (part, chunk) in parts(spec).into_iter().enumerate() {
            let fits = groups.last().is_some_and(|g| {
                !g.is_empty() && bytes + chunk.len() <= PART_BYTES && g.len() < MAX_GROUP_ROWS
            });
            if !fits {
                groups.push(Vec::new());
                bytes = 0;
            }
            bytes += chunk.len();
            if let Some(group) = groups.last_mut() {
                group.push(SpecPart {
                    job_id,
                    part: part as i64,
                    chunk,
                });
            }
        }
    }
    groups
}

/// Rows of one insert of parts at most (three parameters a row, well
/// within SQLite's 32,766).
const MAX_GROUP_ROWS: usize = 1_000;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parts_join_to_the_spec_and_end_on_characters() {
        assert_eq!(parts(""), [""]);
        assert_eq!(parts("{}"), ["{}"]);
        // A three-byte character across the boundary moves to the next part.
        let spec = format!(
            "{}€{}",
            "a".repeat(PART_BYTES - 1),
            "b".repeat(PART_BYTES + 5)
        );
        let cut = parts(&spec);
        assert_eq!(cut.concat(), spec);
        assert_eq!(cut[0].len(), PART_BYTES - 1);
        assert!(cut.iter().all(|p| p.len() <= PART_BYTES));
        assert_eq!(cut.len(), 3);
    }

    #[test]
    fn groups_hold_a_part_of_text_and_small_specs_together() {
        let large = "x".repeat(3 * PART_BYTES + 1);
        let specs = [("a", "{}"), ("b", large.as_str()), ("c", "[]"), ("d", "{}")];
        let grouped = groups(specs);
        let rows: Vec<(&str, i64)> = grouped
            .iter()
            .flatten()
            .map(|p| (p.job_id, p.part))
            .collect();
        assert_eq!(
            rows,
            [
                ("a", 0),
                ("b", 0),
                ("b", 1),
                ("b", 2),
                ("b", 3),
                ("c", 0),
                ("d", 0)
            ]
        );
        for group in &grouped {
            let bytes: usize = group.iter().map(|p| p.chunk.len()).sum();
            assert!(group.len() == 1 || bytes <= PART_BYTES, "{bytes}");
        }
        // "a" rides with b's first part only if it fits: b's parts are whole.
        assert_eq!(
            grouped.len(),
            5,
            "{:?}",
            grouped.iter().map(Vec::len).collect::<Vec<_>>()
        );
    }
}
