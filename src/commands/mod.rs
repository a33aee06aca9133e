//! Commands of the `farsight` binary that are more than a call into the library: `farsight bench`
//! ([`bench`]), `farsight calibrate` ([`calibrate`]) and `farsight load` ([`load`]). The other
//! commands live in `src/main.rs`.

pub mod bench;
pub mod calibrate;
pub mod load;
