//! nscbf-control: the paper's controller for a 7-DoF arm.
//!
//! Nominal controller k^d (Sec. III): Cartesian impedance (14), null-space impedance (15) toward q_D (16),
//! gravity compensation, torque and torque-rate limits. Safety layer (Sec. IV): one barrier (31) per link
//! capsule and obstacle point, an energy tank (38)-(43), positivity (44), and the QP (45) over
//! z = [dk_n, dd_n], solved with Clarabel. The crate knows nothing of Python or of the simulator.

mod error;
mod settings;
mod nullspace;
mod q_desired;
mod impedance;
mod limits;
mod observer;
mod telemetry;
mod controller;
pub mod safety;

pub use controller::{ControlInput, Controller, Obstacle, ObstacleShape, TaskReference};
pub use error::{ControlError, SettingsError};
pub use settings::{ControllerSettings, Variant};
pub use telemetry::{NominalTelemetry, Telemetry, NOMINAL_TELEMETRY_SCHEMA};
