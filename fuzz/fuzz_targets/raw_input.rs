#![no_main]
//! cargo-fuzz target `raw_input`: see `fuzz/targets.rs`.

#[path = "../targets.rs"]
mod targets;

libfuzzer_sys::fuzz_target!(|data: &[u8]| targets::raw_input(data));
