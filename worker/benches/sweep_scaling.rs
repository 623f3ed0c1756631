//! A Figure 7-sized sweep (37 crank speeds x 11 values of l3, the paper's
//! ranges) timed on 1 and on 2 rayon threads: the parallel speed-up of the
//! study layer. One sweep per thread count is seconds of work, so this is a
//! plain timed run, not a criterion sampling loop; it also checks that both
//! runs produce the same bytes.
//!
//! `cargo bench -p chaoslab-worker --bench sweep_scaling`

use chaoslab_worker::control::{CancelToken, NoProgress};
use chaoslab_worker::study::{Limits, RunContext, parse, run};
use std::time::Instant;

#[path = "common/fig7.rs"]
mod fig7;

fn main() {
    let spec = fig7::sized_sweep();
    let job = parse(&spec, &Limits::default()).expect("valid");
    let mut bytes = Vec::new();
    let mut seconds = Vec::new();
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("pool");
        let cancel = CancelToken::new();
        let started = Instant::now();
        let out = pool
            .install(|| {
                run(
                    &job,
                    RunContext {
                        progress: &NoProgress,
                        cancel: &cancel,
                        checkpoint: None,
                    },
                )
            })
            .expect("sweep");
        let elapsed = started.elapsed().as_secs_f64();
        println!("fig7-sized sweep (407 points), {threads} thread(s): {elapsed:.2} s");
        seconds.push(elapsed);
        bytes.push(serde_json::to_vec(&out.result).expect("json"));
    }
    assert!(bytes[0] == bytes[1], "results differ between thread counts");
    println!(
        "speed-up 1 -> 2 threads: {:.2}x (identical result bytes)",
        seconds[0] / seconds[1]
    );
}
