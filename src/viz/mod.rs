//! Visualisation: the Rerun entity tree ([`paths`]), shared colours ([`style`]),
//! recording sinks ([`recording`]), default layouts ([`blueprint`]), loggers, and
//! paper-style figures ([`figure`]). Reads what
//! the lower layers produced; nothing below imports it.

pub mod blueprint;
pub mod episode;
pub mod figure;
pub mod graph;
pub mod inspection;
pub mod paths;
pub mod perception;
pub mod recording;
pub mod rollout;
pub mod snapshot;
pub mod style;
