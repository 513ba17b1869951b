//! Reliability suites, short forms (one test binary: each extra binary links the model again).
//! Long forms: scripts/overload.sh, scripts/crash.sh, scripts/fuzz.sh; figures in docs/RELIABILITY.md.

mod common;
mod connections;
mod crash;
mod fuzz;
mod overload;
mod restart;
#[path = "../support/mod.rs"]
mod support;
