//! Scenario families on real maps and recorded NGSIM scenes, seeded and reproducible.

pub mod family;

pub use family::Family;
