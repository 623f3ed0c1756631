//! What a model's time is: iterations of a map, seconds of the five-bar
//! mechanism, or the dimensionless time of Duffing's and Lorenz's
//! equations.
//!
//! Results carry their model typed ([`ModelType`]), so whoever reads one
//! back (the server's plots and CSV tables) asks the model's [`Clock`]
//! whether its samples are iterates or a curve, which observable is the
//! time and in what unit, instead of guessing from a series' name or an
//! exponent's unit string. The answers sit beside the model table they
//! follow from.

use super::model_type::ModelType;

/// How a model's time is counted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Clock {
    /// A map: time is the iteration count `n`.
    Iterations,
    /// A flow in physical time `t`, in seconds.
    Seconds,
    /// A flow in the dimensionless time `t` of its equations.
    TimeUnits,
}

impl Clock {
    /// Whether the model is a map (its samples are iterates, not a curve).
    pub fn is_map(self) -> bool {
        self == Clock::Iterations
    }

    /// The observable that is the time: `n` or `t`.
    pub fn observable(self) -> &'static str {
        match self {
            Clock::Iterations => "n",
            Clock::Seconds | Clock::TimeUnits => "t",
        }
    }

    /// The unit of one step of the time: `iteration`, `s` or `1`.
    pub fn unit(self) -> &'static str {
        match self {
            Clock::Iterations => "iteration",
            Clock::Seconds => "s",
            Clock::TimeUnits => "1",
        }
    }
}

impl ModelType {
    /// How the model's time is counted.
    pub fn clock(self) -> Clock {
        match self {
            ModelType::Logistic | ModelType::Henon => Clock::Iterations,
            ModelType::FiveBar => Clock::Seconds,
            ModelType::Duffing | ModelType::Lorenz => Clock::TimeUnits,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_clock_agrees_with_the_model_table() {
        for model in ModelType::ALL {
            let clock = model.clock();
            assert_eq!(clock.is_map(), model.is_map(), "{model:?}");
            assert!(
                model.observables().contains(&clock.observable()),
                "{model:?} has no observable {}",
                clock.observable()
            );
            assert_eq!(
                model.exponent_unit(),
                match clock {
                    Clock::Iterations => "1/iteration",
                    Clock::Seconds => "1/s",
                    Clock::TimeUnits => "1/time unit",
                },
                "{model:?}"
            );
            if clock == Clock::Seconds {
                assert_eq!(model.unit(clock.observable()), "s");
            }
        }
    }
}
