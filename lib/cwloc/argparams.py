"""Command-line options generated from the parameter dataclasses, and the input/output
options, shared by the CLI and the Blender batch scripts so every option has one name and one
declaration everywhere (``--n-f``, ``--tau``, ``--cache-dir`` …); the parameters' help is the
fields' metadata (``cwloc.params``)."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from cwloc.params import GROUPS, PRESETS, IndexParams, LocalizeParams, param_info, preset


def add_params(parser: argparse.ArgumentParser, cls: type) -> None:
    """One ``--name`` option per dataclass field, in an option group per metadata group.

    The options default to None (the dataclass default, or ``--preset``'s value)."""
    infos = param_info(cls)
    for group in dict.fromkeys([*GROUPS, *(i.group for i in infos)]):
        members = [i for i in infos if i.group == group]
        if not members:
            continue
        options = parser.add_argument_group(f"{group} ({cls.__name__})")
        for info in members:
            used = "" if len(info.methods) > 6 else f"; methods {', '.join(info.methods)}"
            help_text = f"{info.label}: {info.description} (default {info.default}{used})"
            flag = "--" + info.name.replace("_", "-")
            if info.type is bool:  # --zoom / --no-zoom
                options.add_argument(flag, dest=info.name, action=argparse.BooleanOptionalAction,
                                     help=help_text)  # fmt: skip
                continue
            options.add_argument(
                flag,
                dest=info.name,
                type=info.type if info.type in (int, float) else str,
                choices=info.choices,
                help=help_text,
            )


def add_io_options(
    parser: argparse.ArgumentParser, outputs: bool = True, ambiguous: bool = True
) -> None:
    """The model's database and the cache folder; with ``outputs`` also the localization's
    inputs and outputs: known intrinsics, JSON results, hloc's pose file."""
    parser.add_argument(
        "--database", type=Path, help="COLMAP database.db (default: beside the model)"
    )
    parser.add_argument("--cache-dir", type=Path, help="index cache folder (default $CWLOC_CACHE, "
                        "else ~/.cache/cwloc; in Blender the extension's storage)")  # fmt: skip
    if not outputs:
        return
    parser.add_argument(
        "--intrinsics", type=Path, help="hloc file: name MODEL width height params…"
    )
    parser.add_argument("--out", type=Path, help="write all results as JSON")
    parser.add_argument("--poses", type=Path, help="write 'name qw qx qy qz tx ty tz' lines")
    if not ambiguous:  # a clip: one camera path, no ambiguous photos to write
        return
    parser.add_argument("--write-ambiguous", action="store_true",
                        help="also write ambiguous photos' best candidate to --poses")  # fmt: skip


def add_all_params(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--preset",
        choices=list(PRESETS),
        help="start from this preset of the query parameters (options given override it)",
    )
    add_params(parser, IndexParams)
    add_params(parser, LocalizeParams)


def build_params(cls: type, args: argparse.Namespace):
    """The dataclass ``cls`` from the options :func:`add_params` added (and ``--preset``)."""
    given = {i.name: getattr(args, i.name) for i in param_info(cls)}
    given = {k: v for k, v in given.items() if v is not None}
    name = getattr(args, "preset", None)
    if cls is LocalizeParams and name:
        return replace(preset(name, given.get("method", "cw")), **given)
    return cls(**given)


def params_from_args(args: argparse.Namespace) -> tuple[IndexParams, LocalizeParams]:
    return build_params(IndexParams, args), build_params(LocalizeParams, args)
