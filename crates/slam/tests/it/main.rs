//! Integration tests of the slam crate (one test binary): config presets
//! with overrides, and short end-to-end runs on small synthetic sequences, clean and with faults.
//! They check the run folder's completeness and the defined behaviour on faults, not
//! accuracy at paper settings (that is what the acceptance runs measure).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod box_room;
mod configs;
mod faults;
mod library;
mod pipeline;
mod resume;
mod submaps;
mod tracking;
