"""Write tests/data/checkpoint_v2.pt: checkpoints of format version 2 to load in later
versions of the library (tests/test_checkpoint_fixture.py).

Small layers, built with fixed seeds, learn a deterministic stream with the PyTorch
backend; the file holds their state dicts (with ``_metadata``, so the recorded format
versions), their constructor arguments as JSON (only the few that define the buffers'
shapes and the learning rule), a probe input each and their eval-mode outputs on it.
Tensors, strings and dicts only: it loads with ``torch.load(weights_only=True)``.

    python tests/data/make_checkpoint_fixture.py                 # write the file
    python tests/data/make_checkpoint_fixture.py --check-native  # native == torch?

Written at commit 5232a44 (torch-incsfa 0.2.0.dev0). Do not regenerate it to make a
failing test pass: a later version must load what this one saved.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import torch
from torch import Tensor, nn

OUT = Path(__file__).with_name("checkpoint_v2.pt")
FEATURES = 12  # inputs per sample (16 pixels for the receptive fields)
STEPS = 400  # beyond the first re-orthonormalisations: the subspace statistics are set
STREAMS = 3

# name -> (class, constructor arguments): JSON, the minimum that fixes the state's shapes
LAYERS: dict[str, dict] = {
    "ccipca_whiten": {
        "class": "CCIPCA",
        "kwargs": {"in_features": FEATURES, "n_components": 4, "whiten": True},
    },
    "incsfa_eigen": {
        "class": "IncSFA",
        "kwargs": {"in_features": FEATURES, "out_features": 3, "whitening_dim": 6},
    },
    "incsfa_cimca": {
        "class": "IncSFA",
        "kwargs": {
            "in_features": FEATURES,
            "out_features": 3,
            "whitening_dim": 6,
            "rule": "cimca",
            "lr": 0.005,
        },
    },
    "incsfa_streams": {  # learns (B, T, I): 3 parallel streams
        "class": "IncSFA",
        "kwargs": {"in_features": FEATURES, "out_features": 3, "whitening_dim": 6},
        "streams": STREAMS,
    },
    "receptive_fields": {  # 4 fields of 2 x 2 pixels on a 4 x 4 image
        "class": "ReceptiveFields",
        "layer_cls": "IncSFA",
        "kwargs": {
            "image_size": [4, 4],
            "field_size": [2, 2],
            "stride": [2, 2],
            "out_features": 2,
            "whitening_dim": 3,
        },
    },
}


def build(spec: dict) -> nn.Module:
    """The layer of one entry of ``LAYERS``, in the constructor of the version that writes
    the file (the test builds it in today's constructor: its own ``_build``)."""
    import torch_incsfa

    kwargs = dict(spec["kwargs"])
    cls = getattr(torch_incsfa, spec["class"])
    if spec["class"] == "ReceptiveFields":
        for key in ("image_size", "field_size", "stride"):
            kwargs[key] = tuple(kwargs[key])
        return cls(getattr(torch_incsfa, spec["layer_cls"]), **kwargs)
    return cls(**kwargs)


def in_features(spec: dict) -> int:
    if spec["class"] == "ReceptiveFields":
        h, w = spec["kwargs"]["image_size"]
        return h * w
    return spec["kwargs"]["in_features"]


def stream(seed: int, steps: int, features: int, streams: int | None = None) -> Tensor:
    """Slowly varying sources (random walks) mixed into ``features`` inputs plus noise."""
    g = torch.Generator().manual_seed(seed)
    lead = (streams,) if streams else ()
    sources = torch.randn(*lead, steps, 4, generator=g, dtype=torch.float64).cumsum(-2) * 0.2
    mixing = torch.randn(4, features, generator=g, dtype=torch.float64)
    noise = 0.1 * torch.randn(*lead, steps, features, generator=g, dtype=torch.float64)
    return (1.0 + sources @ mixing + noise).float()


def make(backend: str) -> dict[str, dict]:
    """Every layer trained with ``backend``: state dict, probe and eval outputs."""
    os.environ["TORCH_INCSFA_BACKEND"] = backend  # the layers keep backend="auto"
    out = {}
    for i, (name, spec) in enumerate(LAYERS.items()):
        torch.manual_seed(100 + i)
        layer = build(spec).train()
        features = in_features(spec)
        with torch.no_grad():
            layer(stream(i, STEPS, features, spec.get("streams")))
            layer.eval()
            probe = stream(1000 + i, 16, features)
            outputs = layer(probe)
        state = layer.state_dict()
        assert all(torch.isfinite(v).all() for v in state.values() if v.is_floating_point())
        out[name] = {"state_dict": state, "probe": probe, "outputs": outputs}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check-native", action="store_true")
    args = parser.parse_args()
    reference = make("torch")
    if args.check_native:
        native = make("native")
        for name in LAYERS:
            worst = 0.0
            for part in ("outputs",):
                a, b = reference[name][part], native[name][part]
                worst = max(worst, float((a - b).abs().max() / a.abs().max()))
            for key, a in reference[name]["state_dict"].items():
                b = native[name]["state_dict"][key]
                torch.testing.assert_close(b, a, rtol=2e-4, atol=2e-4, msg=f"{name}: {key}")
            torch.testing.assert_close(
                native[name]["outputs"], reference[name]["outputs"], rtol=2e-4, atol=2e-4
            )
            print(f"{name}: native == torch within 2e-4 (outputs: relative {worst:.1e})")
        return
    for name, entry in reference.items():  # the version-2 statistics are set (not by
        if LAYERS[name]["kwargs"].get("rule") != "cimca":  # rule='cimca', which has none)
            counts = [int(v) for k, v in entry["state_dict"].items() if k.endswith("frame_count")]
            assert any(counts), name
    fixture = {
        "description": "torch-incsfa checkpoint format version 2, from "
        "tests/data/make_checkpoint_fixture.py (commit 5232a44, backend='torch')",
        "layers": json.dumps(LAYERS),
        "checkpoints": {name: entry["state_dict"] for name, entry in reference.items()},
        "probes": {name: entry["probe"] for name, entry in reference.items()},
        "outputs": {name: entry["outputs"] for name, entry in reference.items()},
    }
    torch.save(fixture, OUT)
    print(f"wrote {OUT} ({OUT.stat().st_size} bytes)")


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # this checkout's package
    main()
