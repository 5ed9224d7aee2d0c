"""A seed ensemble: several U-nets of one input mode whose maps are averaged, in one file.

    python -m perception.ensemble A.pt B.pt [C.pt ...] --out E.pt

writes one weights file holding every member (each as `perception.train` wrote it).
`perception.unet.load_weights` reads it as a :class:`SuctionUNetEnsemble`, which the
detector LeafSystem, `perception.predict`, `perception.evaluate` and
`perception.inference` run as they run one network: its map is the mean of the
members' probabilities. Networks trained alike from different seeds disagree most
at the edges of the graspable regions, where one output cell decides a top-1; the
mean map is steadier there, at one forward pass per member.

The members must share the input mode, the width and the point encoding (a map
averaged over inputs encoded differently would mean nothing). A file is
``{"members": [weights dict, ...], "mode", "in_channels", "width", "meta"}``.
"""

import argparse
from pathlib import Path

import torch
from torch import nn

from perception.encoding import PerceptionError, points_encoding
from perception.errors import cli_entry
from perception.unet import (
    SuctionUNet,
    atomic_torch_save,
    load_weights,
    network_from_payload,
)

PROBABILITY_EPS = 1e-6  # logits of the mean map are taken within [eps, 1 - eps]


class SuctionUNetEnsemble(nn.Module):
    """The mean probability map of several :class:`SuctionUNet` of one mode and width."""

    def __init__(self, members: list[SuctionUNet]):
        super().__init__()
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least 2 members, got {len(members)}")
        shapes = {(m.in_channels, m.width) for m in members}
        if len(shapes) != 1:
            raise ValueError(f"expected members of one input size and width, got {shapes}")
        self.members = nn.ModuleList(members)
        self.in_channels, self.width = shapes.pop()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Mean probabilities (B, 1, H/2, W/2) in 0..1."""
        return torch.stack([member(x) for member in self.members]).mean(dim=0)

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        """The logits of the mean map (not the mean of the logits)."""
        return torch.logit(self.forward(x), eps=PROBABILITY_EPS)


def ensemble_from_payload(payload: dict, *, where: str, mode: str | None = None,
                          device: str = "cpu") -> tuple[SuctionUNetEnsemble, str, dict]:
    """An ensemble from a loaded weights dict with ``members``: (model, mode, meta)."""
    members = payload["members"]
    if not isinstance(members, list) or len(members) < 2:
        raise PerceptionError("expected a list of at least 2 member weights dicts",
                              path=where, key="members")
    loaded = [network_from_payload(member, where=f"{where}: members[{i}]", mode=mode,
                                   device=device) for i, member in enumerate(members)]
    _check_alike([(f"{where}: members[{i}]", *item) for i, item in enumerate(loaded)])
    meta = payload.get("meta") if isinstance(payload.get("meta"), dict) else {}
    model = SuctionUNetEnsemble([m for m, _, _ in loaded]).to(device).eval()
    return model, loaded[0][1], {**meta, "points": points_encoding(loaded[0][2])}


def _check_alike(loaded: list[tuple[str, SuctionUNet, str, dict]]) -> None:
    """Raises PerceptionError naming the first member unlike the first in mode, width or
    point encoding."""
    _, first, first_mode, first_meta = loaded[0]
    for where, model, file_mode, meta in loaded[1:]:
        for key, got, expected in (("mode", file_mode, first_mode),
                                   ("width", model.width, first.width),
                                   ("meta.points", points_encoding(meta),
                                    points_encoding(first_meta))):
            if got != expected:
                raise PerceptionError(f"expected the first member's {key} {expected!r}, got "
                                      f"{got!r}: an ensemble's members must be alike",
                                      path=where, key=key)


def write_ensemble(paths: list[str | Path], out: str | Path) -> dict:
    """Writes the ensemble of the weights files ``paths`` to ``out`` (atomically); returns
    its meta. Raises PerceptionError naming the file for a bad or mismatched member."""
    if len(paths) < 2:
        raise PerceptionError(f"expected at least 2 weights files, got {len(paths)}",
                              key="weights")
    payloads, loaded = [], []
    for path in paths:
        model, mode, meta = load_weights(path)  # checked: names the file if it is bad
        if isinstance(model, SuctionUNetEnsemble):
            raise PerceptionError("is an ensemble already; expected one network's weights",
                                  path=str(path))
        loaded.append((str(path), model, mode, meta))
        payloads.append(torch.load(path, map_location="cpu", weights_only=True))
    _check_alike(loaded)
    _, first, mode, first_meta = loaded[0]
    meta = {"points": points_encoding(first_meta), "ensemble_of": [str(p) for p in paths],
            "member_seeds": [m.get("seed") for _, _, _, m in loaded]}
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_torch_save({"members": payloads, "mode": mode, "in_channels": first.in_channels,
                       "width": first.width, "meta": meta}, out)
    return meta


@cli_entry
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m perception.ensemble",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("weights", nargs="+", help="weights files of one mode and width")
    parser.add_argument("--out", required=True, help="the ensemble's weights file")
    args = parser.parse_args(argv)
    if Path(args.out).resolve() in {Path(w).resolve() for w in args.weights}:
        raise PerceptionError("would overwrite one of its members; expected a new file",
                              path=args.out, key="--out")
    meta = write_ensemble(args.weights, args.out)
    print(f"wrote {args.out}: the mean of {len(args.weights)} networks (seeds "
          f"{meta['member_seeds']}, points {meta['points']!r})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
