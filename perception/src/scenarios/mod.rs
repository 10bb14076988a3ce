//! Scenario families on real maps and recorded NGSIM scenes, seeded and reproducible.

pub mod build;
pub mod catalog;
pub mod family;
pub mod perturb;
pub mod pseudo_ego;
pub mod route_check;

pub use build::{ScenarioError, build, build_on_map};
pub use catalog::{Catalog, CatalogError, Loaded};
pub use family::Family;
pub use perturb::{Perturbation, perturb_start};
pub use pseudo_ego::{PseudoEgo, pseudo_ego_world};
