#!/usr/bin/env python3
"""Chooses the int8 format of the quantised ESRGAN models for the CPU at hand.

    cpu_int8.py [--cpuinfo FILE]      (default /proc/cpuinfo)

Prints one tab-separated line: FORMAT, the CPU model, the flags that matter, and the reason.
Standard library only: it runs before any venv exists.

ONNX Runtime's U8S8 kernels (uint8 activations x int8 weights) on x86 multiply pairs of bytes into
int16 with saturation (vpmaddubsw) unless the CPU has VNNI (vpdpbusd, 32-bit sums). Measured on an
AVX2-only AMD EPYC (docs/SR.md): U8S8 26.8 dB against fp32, U8S8 with reduce_range (7-bit weights,
so no pair sum can saturate) 48.0 dB, U8U8 48.1 dB, S8S8 36.7 dB; the bound is 44 dB.
  - VNNI (avx512_vnni, avx_vnni or amx_int8): U8S8, the fast and exact path;
  - AVX2 (with or without AVX-512) but no VNNI: U8S8-reduce-range, ONNX Runtime's own remedy for
    these machines, which keeps the U8S8 kernels;
  - no AVX2: U8U8, whose kernels widen to 16 bits before multiplying and never saturate.
"""
import argparse
import sys

VNNI = ("avx512_vnni", "avx_vnni", "amx_int8")
SHOWN = ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "amx_int8")


def read(path):
    model, flags = "unknown", None
    with open(path) as f:
        for line in f:
            key, _, value = line.partition(":")
            key = key.strip()
            if key == "model name" and model == "unknown":
                model = value.strip()
            elif key == "flags" and flags is None:
                flags = set(value.split())
    if flags is None:
        raise SystemExit(f"{path}: no 'flags' line (not a /proc/cpuinfo?)")
    return model, flags


def choose(flags):
    vnni = [f for f in VNNI if f in flags]
    if vnni:
        return "U8S8", f"VNNI ({', '.join(vnni)}): U8S8 sums pairs in 32 bits"
    if "avx2" in flags:
        return "U8S8-reduce-range", "AVX2 without VNNI: 7-bit weights keep U8S8's int16 pair sums from saturating"
    return "U8U8", "no AVX2: U8U8 never saturates"


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cpuinfo", default="/proc/cpuinfo")
    a = ap.parse_args()
    model, flags = read(a.cpuinfo)
    fmt, why = choose(flags)
    shown = ",".join(f for f in SHOWN if f in flags) or "none"
    print(f"{fmt}\t{model}\t{shown}\t{why}")


if __name__ == "__main__":
    sys.exit(main())
