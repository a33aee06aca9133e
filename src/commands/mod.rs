//! Commands of the `farsight` binary that are more than a call into the library: `farsight bench`
//! ([`bench`]), `farsight calibrate` ([`calibrate`]), `farsight load` ([`load`]) and `farsight
//! learner export|import|merge` ([`learner`]). The other commands live in `src/main.rs`.

pub mod bench;
pub mod calibrate;
pub mod learner;
pub mod load;
