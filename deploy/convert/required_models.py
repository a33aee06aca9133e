#!/usr/bin/env python3
"""Prints the model files a configuration needs, one per line: what the set-up must install.

    required_models.py CONFIG.toml      (deploy/models.sh passes config/default.toml)

A model is required when the configuration names it for a detector ([detect.near], [detect.far])
or for an SR magnification whose engine is "onnx" ([sr.x2], [sr.x4]). Everything else the set-up
installs is optional: its failure is recorded, not fatal. Standard library only (tomllib).
"""
import sys
import tomllib


def required(cfg):
    out = []
    for branch in ("near", "far"):
        model = cfg.get("detect", {}).get(branch, {}).get("model")
        if model:
            out.append(model)
    for key, engine in cfg.get("sr", {}).items():
        if isinstance(engine, dict) and engine.get("engine") == "onnx" and engine.get("model"):
            out.append(engine["model"])
    return sorted(set(out))


def main():
    if len(sys.argv) != 2:
        raise SystemExit("usage: required_models.py CONFIG.toml")
    try:
        with open(sys.argv[1], "rb") as f:
            cfg = tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise SystemExit(f"{sys.argv[1]}: {e}")
    for name in required(cfg):
        print(name)


if __name__ == "__main__":
    main()
