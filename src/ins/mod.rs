//! Inertial navigation (paper Sec. IV): the state, its mechanization (eqns 5–9) and the
//! linearized error model with its discretization (eqns 10–16).

pub mod error_model;
pub mod gap;
pub mod mechanization;
pub mod noise;
pub mod propagator;
pub mod step;

pub use error_model::{discretize, error_dynamics, Discrete};
pub use mechanization::{propagate, ImuSample, NavState};
pub use noise::{ImuNoise, NoiseError};
pub use step::step_with_cov;
