"""The ``videomvs`` command line.

A thin dispatcher: each sub-command is a dataclass config (parsed by tyro, one docstring per field) and a
``run(config) -> int`` function in ``videomvs.commands.<module>``. Modules are imported only when their
command runs, so ``videomvs --help`` stays fast. Errors derived from :class:`videomvs.errors.VideomvsError`
are printed without a traceback and give exit status 2.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from typing import Sequence

# name -> (module, config class, one-line help)
COMMANDS: dict[str, tuple[str, str, str]] = {
    "demo": ("videomvs.commands.demo", "DemoConfig", "generate a synthetic scene, predict, write pictures and metrics"),
    "predict": ("videomvs.commands.predict", "PredictConfig", "predict depth maps for a scene, online"),
    "evaluate": ("videomvs.commands.evaluate", "EvaluateConfig", "recompute metrics of saved predictions"),
    "keyframes": ("videomvs.commands.keyframes", "KeyframesConfig", "write an official-format keyframe index file"),
    "bench": ("videomvs.commands.bench", "BenchConfig", "time the online step per stage"),
    "import-official": ("videomvs.commands.import_official", "ImportOfficialConfig", "convert official DeepVideoMVS weights to safetensors"),
    "synth": ("videomvs.commands.synth", "SynthConfig", "generate a synthetic posed RGB-D scene"),
    "convert": ("videomvs.commands.convert", "ConvertConfig", "convert a dataset or capture into the scene layout"),
    "evaluate-suite": ("videomvs.commands.evaluate_suite", "EvaluateSuiteConfig", "evaluate every scene under a root, paper-style tables"),
    "fuse": ("videomvs.commands.fuse", "FuseConfig", "TSDF-fuse depth maps into a coloured mesh"),
    "mesh-metrics": ("videomvs.commands.mesh_metrics", "MeshMetricsConfig", "accuracy/completeness/F-score of a mesh against a reference"),
    "video": ("videomvs.commands.video", "VideoConfig", "write an mp4 of input | prediction | ground truth | error"),
    "train": ("videomvs.commands.train", "TrainConfig", "train the pair or fusion network"),
    "export-weights": ("videomvs.commands.export_weights", "ExportWeightsConfig", "export a training run to safetensors weights"),
}


def _usage() -> str:
    lines = ["usage: videomvs COMMAND [ARGS...]   (videomvs COMMAND --help for its options)", "", "commands:"]
    width = max(len(n) for n in COMMANDS)
    for name, (module, _, help_) in COMMANDS.items():
        if importlib.util.find_spec(module) is not None:
            lines.append(f"  {name:<{width}}  {help_}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``videomvs`` console script; returns the exit status."""

    from videomvs.errors import VideomvsError

    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    name = argv[0]
    if name not in COMMANDS or importlib.util.find_spec(COMMANDS[name][0]) is None:
        print(f"videomvs: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name, config_name, help_ = COMMANDS[name]
    module = importlib.import_module(module_name)
    config_cls = getattr(module, config_name)

    import tyro

    config = tyro.cli(config_cls, args=argv[1:], prog=f"videomvs {name}", description=help_)
    try:
        status = module.run(config)
    except VideomvsError as exc:
        print(f"videomvs {name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"videomvs {name}: interrupted", file=sys.stderr)
        return 130
    return int(status or 0)


if __name__ == "__main__":
    sys.exit(main())
