//! Any bytes into the spec parser: never a panic, and every refusal is
//! either "not JSON" or a list of field errors, each naming a well-formed
//! JSON Pointer (RFC 6901) and a reason. The limits are small so that a
//! valid spec costs the fuzzer little; the parser checks sizes against
//! them before it lays anything out.
#![no_main]

use chaoslab_worker::study::{Limits, ParseError, parse_json};
use libfuzzer_sys::fuzz_target;

fn well_formed_pointer(pointer: &str) -> bool {
    if pointer.is_empty() {
        return true;
    }
    let Some(rest) = pointer.strip_prefix('/') else {
        return false;
    };
    // `~` only as the escapes `~0` and `~1`.
    let bytes = rest.as_bytes();
    bytes
        .iter()
        .enumerate()
        .all(|(i, &b)| b != b'~' || matches!(bytes.get(i + 1), Some(b'0' | b'1')))
}

fuzz_target!(|data: &[u8]| {
    let limits = Limits {
        max_sweep_points: 64,
        max_steps_per_simulation: 1_000_000,
        max_samples: 10_000,
        max_evaluations: 64,
        max_analyze_points: 10_000,
        max_bifurcation_points: 100,
        max_job_steps: 10_000_000,
        ..Limits::default()
    };
    match parse_json(data, &limits) {
        Ok(job) => {
            // A checked job knows its size.
            let _ = job.work_units();
        }
        Err(ParseError::Malformed(detail)) => assert!(!detail.is_empty()),
        Err(ParseError::Invalid(error)) => {
            assert!(!error.errors.is_empty(), "an invalid spec with no error");
            for e in &error.errors {
                assert!(
                    well_formed_pointer(&e.pointer),
                    "pointer {:?} is not a JSON Pointer",
                    e.pointer
                );
                assert!(!e.reason.is_empty(), "no reason at {}", e.pointer);
                assert!(
                    e.pointer.len() < 2048 && e.reason.len() < 2048,
                    "an error echoes too much"
                );
            }
        }
    }
});
