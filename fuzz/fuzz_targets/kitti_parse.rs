#![no_main]
//! cargo-fuzz target `kitti_parse`: see `fuzz/targets.rs`.

#[path = "../targets.rs"]
mod targets;

libfuzzer_sys::fuzz_target!(|data: &[u8]| targets::kitti_parse(data));
