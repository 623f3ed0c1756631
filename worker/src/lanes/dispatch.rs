//! The lane kernels compiled twice, for the baseline x86-64 target and for
//! AVX2, and the choice between them made at run time.
//!
//! The release binary must run on any x86-64, whose baseline has SSE2 (two
//! f64 per vector), and use AVX2 (four) where the CPU has it. A function
//! gets AVX2 code only if it carries `#[target_feature(enable = "avx2")]`
//! or is inlined into one that does, so [`vectorised`] runs a lane kernel
//! (a closure around one lane step or one stretch of map iterations)
//! inside such a function when the CPU has AVX2, and directly otherwise;
//! everything the kernel's hot loop calls is `#[inline(always)]` (the
//! lane step drivers, the models' equations, [`super::Real`]'s operators)
//! so that it is compiled into both copies. The choice is made once
//! ([`is_x86_feature_detected!`], or `CHAOSLAB_SIMD=baseline` in the
//! environment) and then read from an atomic, a load per lane step.
//!
//! Both copies give the same bits: every lane operation is an IEEE add,
//! subtract, multiply, divide, square root, comparison or bit operation,
//! correctly rounded whatever the vector width, and no operation is fused
//! (Rust never contracts `a * b + c`, and FMA is not enabled, so not even
//! an explicit `mul_add` would change instruction). The proptest
//! `simulate::tests::avx2_and_baseline_lanes_give_the_same_bytes` runs
//! every model and both integrators through both copies.
//!
//! Why a module of our own rather than the `pulp` crate's
//! `Arch::dispatch`, which hides the same `unsafe`: the two compile to the
//! same thing (a `#[target_feature]` function around an inlined kernel),
//! but `pulp` 0.22 brings five crates the workspace does not build and
//! some 10 s of CPU to every fresh clone's build (docs/BENCHMARKS.md,
//! "AVX2 at run time") for one `unsafe` call, whose soundness is argued
//! in one place here instead. This is the only module
//! of the workspace that may use `unsafe` (`unsafe_code = "deny"` in the
//! workspace, allowed here alone; a test keeps it so), see
//! docs/SECURITY.md.

use std::sync::atomic::{AtomicU8, Ordering};

/// Which copy of the lane kernels runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Simd {
    /// The baseline target's instructions (SSE2 on x86-64).
    Baseline,
    /// AVX2: four f64 per vector.
    Avx2,
}

const UNSET: u8 = 0;
const BASELINE: u8 = 1;
const AVX2: u8 = 2;

/// The copy in use, [`UNSET`] until the first lane kernel runs.
static CHOSEN: AtomicU8 = AtomicU8::new(UNSET);

/// The environment variable that forces the baseline copy (value
/// `baseline`; anything else, or nothing, lets the CPU decide).
pub const SIMD_VARIABLE: &str = "CHAOSLAB_SIMD";

/// Whether this CPU runs the AVX2 copy.
pub fn avx2_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

fn detect() -> u8 {
    let forced = std::env::var(SIMD_VARIABLE).is_ok_and(|v| v.eq_ignore_ascii_case("baseline"));
    if !forced && avx2_available() {
        AVX2
    } else {
        BASELINE
    }
}

#[inline]
fn chosen() -> u8 {
    match CHOSEN.load(Ordering::Relaxed) {
        UNSET => {
            let chosen = detect();
            CHOSEN.store(chosen, Ordering::Relaxed);
            chosen
        }
        chosen => chosen,
    }
}

/// The copy the lane kernels run.
pub fn simd() -> Simd {
    match chosen() {
        AVX2 => Simd::Avx2,
        _ => Simd::Baseline,
    }
}

/// Makes the lane kernels run `wanted` from now on, process-wide (AVX2
/// only where the CPU has it), and answers the copy that will run. For
/// benchmarks and tests that compare the two: results never depend on it.
pub fn set_simd(wanted: Simd) -> Simd {
    let chosen = match wanted {
        Simd::Avx2 if avx2_available() => AVX2,
        _ => BASELINE,
    };
    CHOSEN.store(chosen, Ordering::Relaxed);
    simd()
}

/// Runs `kernel` compiled for the best instruction set this CPU has.
/// `kernel` and what it calls must be inlined into it (`#[inline(always)]`
/// down to the arithmetic) for the AVX2 copy to be AVX2 code; what is not
/// inlined runs as compiled for the baseline target, which is correct,
/// only slower.
#[inline]
pub fn vectorised<R>(kernel: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    if chosen() == AVX2 {
        // SAFETY: `on_avx2` is only unsafe to call on a CPU without AVX2,
        // whose instructions would fault there; AVX2 is chosen only when
        // `is_x86_feature_detected!("avx2")` said this CPU has it
        // (`detect`, `set_simd`). The closure is ordinary safe Rust.
        #[expect(
            unsafe_code,
            reason = "the one call into code compiled for AVX2, after detecting it"
        )]
        let answer = unsafe { on_avx2(kernel) };
        return answer;
    }
    kernel()
}

/// `kernel`, compiled with AVX2 (and AVX, which it implies) enabled.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn on_avx2<R>(kernel: impl FnOnce() -> R) -> R {
    kernel()
}

/// Held by the tests that switch copies, so that one does not switch
/// under another's comparison (the results would still agree, but the
/// comparison would be moot).
#[cfg(test)]
pub(crate) static SWITCH_IN_TESTS: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn avx2_is_chosen_only_where_the_cpu_has_it() {
        let _serial = SWITCH_IN_TESTS.lock();
        let before = simd();
        assert_eq!(set_simd(Simd::Baseline), Simd::Baseline);
        assert_eq!(vectorised(|| 2 + 2), 4);
        let avx2 = set_simd(Simd::Avx2);
        assert_eq!(avx2 == Simd::Avx2, avx2_available());
        assert_eq!(vectorised(|| 2 + 2), 4);
        set_simd(before);
    }

    /// Only this module may allow `unsafe` (the workspace denies it): no
    /// other source file of the workspace lifts the lint.
    #[test]
    fn no_other_module_allows_unsafe_code() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let mut offenders = Vec::new();
        let mut stack: Vec<_> = ["worker", "server", "fuzz"]
            .iter()
            .map(|d| root.join(d))
            .collect();
        while let Some(dir) = stack.pop() {
            let Ok(entries) = std::fs::read_dir(&dir) else {
                continue;
            };
            for entry in entries.flatten() {
                let path = entry.path();
                if path.is_dir() {
                    if !path.ends_with("target") {
                        stack.push(path);
                    }
                } else if path.extension().is_some_and(|e| e == "rs")
                    && !path.ends_with("lanes/dispatch.rs")
                {
                    let text = std::fs::read_to_string(&path).unwrap_or_default();
                    let lifted = [
                        "allow(unsafe_code",
                        "expect(unsafe_code",
                        "warn(unsafe_code",
                    ];
                    if lifted.iter().any(|l| text.contains(l)) {
                        offenders.push(path);
                    }
                }
            }
        }
        assert!(offenders.is_empty(), "unsafe_code lifted in {offenders:?}");
    }
}
