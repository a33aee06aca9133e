#![no_main]
//! cargo-fuzz target `image_decode`: see `fuzz/targets.rs`.

#[path = "../targets.rs"]
mod targets;

libfuzzer_sys::fuzz_target!(|data: &[u8]| targets::image_decode(data));
