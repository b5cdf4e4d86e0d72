"""The ``videomvs`` command line.

A thin dispatcher: each sub-command is a dataclass config (parsed by tyro, one docstring per field) and a
``run(config) -> int`` function in ``videomvs.commands.<module>``. Modules are imported only when their
command runs, so ``videomvs --help`` stays fast. Errors derived from :class:`videomvs.errors.VideomvsError`
are printed without a traceback and give exit status 2. Ctrl-C (SIGINT) and SIGTERM stop a command through
its clean-up paths (temporary files and folders are removed) with exit status 130 and 143.
"""

from __future__ import annotations

import contextlib
import dataclasses
import difflib
import importlib
import importlib.util
import inspect
import re
import signal
import sys
import threading
import types
import typing
from typing import Any, Callable, Iterator, Sequence

# name -> (module, config class, one-line help)
COMMANDS: dict[str, tuple[str, str, str]] = {
    "demo": ("videomvs.commands.demo", "DemoConfig", "generate a synthetic scene, predict, write pictures and metrics"),
    "predict": ("videomvs.commands.predict", "PredictConfig", "predict depth maps for a scene, online"),
    "evaluate": ("videomvs.commands.evaluate", "EvaluateConfig", "recompute metrics of saved predictions"),
    "adapt": ("videomvs.commands.adapt", "AdaptConfig", "fine-tune weights on one scene, self-supervised (no ground truth)"),
    "keyframes": ("videomvs.commands.keyframes", "KeyframesConfig", "write an official-format keyframe index file"),
    "bench": ("videomvs.commands.bench", "BenchConfig", "time the online step per stage"),
    "import-official": ("videomvs.commands.import_official", "ImportOfficialConfig", "convert official DeepVideoMVS weights to safetensors"),
    "synth": ("videomvs.commands.synth", "SynthConfig", "generate a synthetic posed RGB-D scene"),
    "convert": ("videomvs.commands.convert", "ConvertConfig", "convert a dataset or capture into the scene layout"),
    "evaluate-suite": ("videomvs.commands.evaluate_suite", "EvaluateSuiteConfig", "evaluate every scene under a root, paper-style tables"),
    "fuse": ("videomvs.commands.fuse", "FuseConfig", "TSDF-fuse depth maps into a coloured mesh"),
    "reconstruct": ("videomvs.commands.reconstruct", "ReconstructConfig", "from a capture to a mesh: convert, check, predict, fuse, video"),
    "mesh-metrics": ("videomvs.commands.mesh_metrics", "MeshMetricsConfig", "accuracy/completeness/F-score of a mesh against a reference"),
    "video": ("videomvs.commands.video", "VideoConfig", "write an mp4 of input | prediction | ground truth | error"),
    "train": ("videomvs.commands.train", "TrainConfig", "train the pair or fusion network"),
    "prerender": ("videomvs.commands.prerender", "PrerenderConfig", "render a training run's synthetic frames into its --data.frame-cache"),
    "export-weights": ("videomvs.commands.export_weights", "ExportWeightsConfig", "export a training run to safetensors weights"),
    "export-onnx": ("videomvs.commands.export_onnx", "ExportOnnxConfig", "export the networks of one online step as ONNX graphs"),
}

EXIT_ERROR = 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT
EXIT_TERMINATED = 143  # 128 + SIGTERM


def _available() -> list[str]:
    return [name for name, (module, _, _) in COMMANDS.items() if importlib.util.find_spec(module) is not None]


def _usage() -> str:
    lines = [
        "usage: videomvs COMMAND [ARGS...]   (videomvs COMMAND --help for its options)",
        "       videomvs --version",
        "",
        "commands:",
    ]
    width = max(len(n) for n in COMMANDS)
    available = set(_available())
    for name, (_, _, help_) in COMMANDS.items():
        if name in available:
            lines.append(f"  {name:<{width}}  {help_}")
    return "\n".join(lines)


def version() -> str:
    """The installed package version (the ``version`` of ``pyproject.toml``)."""
    try:
        from importlib.metadata import PackageNotFoundError, version as dist_version

        return dist_version("videomvs")
    except (ImportError, PackageNotFoundError):
        import videomvs

        return getattr(videomvs, "__version__", "unknown")


def _unknown_command(name: str) -> str:
    if name.startswith("-"):
        text = f"videomvs: unknown option {name!r} (options follow the command: videomvs COMMAND --help)"
    else:
        text = f"videomvs: unknown command {name!r}"
        close = difflib.get_close_matches(name, _available(), n=1, cutoff=0.6)
        if close:
            text += f"; did you mean {close[0]!r}?"
    return f"{text}\n\n{_usage()}"


# ---------------------------------------------------------------------------------------------------------------
# help texts: docstrings as plain text (no reST markup), optional values without a "{None}|" metavar

_REST_ROLE = re.compile(r":[a-z]+(?::[a-z]+)?:`~?([^`]+)`")
_REST_LITERAL = re.compile(r"``(.+?)``", re.DOTALL)
_LIST_ITEM = re.compile(r"(?:[-*•]|\d+[.)])\s")


def plain_text(text: str | None) -> str | None:
    """A docstring as terminal text: reST ``literals`` and :role:`targets` become `literals` (a role's ``~``
    keeps the last dotted component), lines of a paragraph are joined, paragraphs and list items stay apart."""
    if text is None:
        return None
    text = inspect.cleandoc(text)
    text = _REST_ROLE.sub(lambda m: f"`{m.group(1).rsplit('.', 1)[-1] if m.group(0).count('~') else m.group(1)}`", text)
    text = _REST_LITERAL.sub(lambda m: f"`{m.group(1)}`", text)
    paragraphs = []
    for block in re.split(r"\n\s*\n", text):
        lines: list[str] = []
        for line in block.splitlines():
            line = line.strip()
            if not line:
                continue
            if lines and not _LIST_ITEM.match(line):
                lines[-1] += " " + line
            else:
                lines.append(line)
        if lines:
            paragraphs.append("\n".join(lines))
    return "\n\n".join(paragraphs)


def description(config_cls: Any, fallback: str) -> str:
    """The help description of a command: its config class docstring as plain text, else ``fallback``.

    Paragraphs are single lines: tyro joins the lines of a paragraph anyway, and the terminal wraps them."""
    doc = config_cls.__doc__ if inspect.isclass(config_cls) else None
    if not doc or (dataclasses.is_dataclass(config_cls) and doc.startswith(f"{config_cls.__name__}(")):
        return fallback
    return plain_text(doc) or fallback


def _strip_none_metavar(metavar: str) -> str:
    """``{None}|PATH`` → ``PATH``, ``{None,fusion,pair}`` → ``{fusion,pair}`` (leaving the option out gives None)."""
    if metavar.startswith("{None}|"):
        return metavar[len("{None}|"):]
    if metavar.startswith("{None,"):
        return "{" + metavar[len("{None,"):]
    return metavar


def _help_registry() -> Any:
    """A tyro constructor registry that cleans field help texts and optional metavars; None for an old tyro."""
    try:
        from tyro.constructors import (
            ConstructorRegistry,
            PrimitiveConstructorSpec,
            PrimitiveTypeInfo,
            StructConstructorSpec,
            StructTypeInfo,
        )
    except ImportError:
        return None
    registry = ConstructorRegistry()
    busy: set[str] = set()  # the rules ask the other rules for the spec they then adjust: no re-entry

    def default_spec(kind: str, get: Callable[[Any], Any], info: Any) -> Any:
        """The spec tyro would build without our rule of ``kind`` (which stays out while it is asked)."""
        busy.add(kind)
        try:
            return get(info)
        finally:
            busy.discard(kind)

    @registry.primitive_rule
    def optional_metavar(type_info: PrimitiveTypeInfo) -> Any:
        if "primitive" in busy:
            return None
        tp = type_info.type
        if typing.get_origin(tp) not in (typing.Union, types.UnionType) or type(None) not in typing.get_args(tp):
            return None
        spec = default_spec("primitive", ConstructorRegistry.get_primitive_spec, type_info)
        if not isinstance(spec, PrimitiveConstructorSpec):
            return spec
        return dataclasses.replace(spec, metavar=_strip_none_metavar(spec.metavar))

    @registry.struct_rule
    def plain_helptexts(info: StructTypeInfo) -> Any:
        if "struct" in busy:
            return None
        spec = default_spec("struct", ConstructorRegistry.get_struct_spec, info)
        if not isinstance(spec, StructConstructorSpec):
            return spec

        def clean(helptext: Any) -> Any:
            if helptext is None:
                return None
            if callable(helptext):
                return lambda: plain_text(helptext())
            return plain_text(helptext)

        fields = tuple(dataclasses.replace(f, helptext=clean(f.helptext)) for f in spec.fields)
        return dataclasses.replace(spec, fields=fields)

    return registry


def parse_config(name: str, config_cls: Any, args: Sequence[str], help_: str = "") -> Any:
    """Parse a command's arguments with tyro (``SystemExit`` for --help and usage errors, as tyro does)."""
    import tyro

    kwargs: dict[str, Any] = {"args": list(args), "prog": f"videomvs {name}", "description": description(config_cls, help_)}
    registry = _help_registry()
    if registry is not None:
        kwargs["registry"] = registry
    return tyro.cli(config_cls, **kwargs)


# ---------------------------------------------------------------------------------------------------------------
# signals


class Terminated(KeyboardInterrupt):
    """Raised in the main thread on SIGTERM, so that SIGTERM runs the same clean-up paths as Ctrl-C."""


def _raise_terminated(signum: int, frame: Any) -> None:
    # A second SIGTERM (e.g. while cleaning up takes long) ends the process at once, as without this handler.
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    raise Terminated()


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM raises :class:`Terminated` (a KeyboardInterrupt); restored afterwards.

    Does nothing outside the main thread (signal handlers can be set only there) or when SIGTERM is ignored.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    try:
        previous = signal.getsignal(signal.SIGTERM)
    except (AttributeError, ValueError):
        yield
        return
    if previous is signal.SIG_IGN:
        yield
        return
    signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)


# ---------------------------------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``videomvs`` console script; returns the exit status."""

    from videomvs.errors import VideomvsError

    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if argv[0] in ("-V", "--version", "version"):
        print(f"videomvs {version()}")
        return 0
    name = argv[0]
    if name not in COMMANDS or importlib.util.find_spec(COMMANDS[name][0]) is None:
        print(_unknown_command(name), file=sys.stderr)
        return EXIT_ERROR
    module_name, config_name, help_ = COMMANDS[name]
    with sigterm_as_interrupt():
        try:
            module = importlib.import_module(module_name)
            config = parse_config(name, getattr(module, config_name), argv[1:], help_)
            status = module.run(config)
        except VideomvsError as exc:
            print(f"videomvs {name}: error: {exc}", file=sys.stderr)
            return EXIT_ERROR
        except Terminated:
            print(f"videomvs {name}: terminated", file=sys.stderr)
            return EXIT_TERMINATED
        except KeyboardInterrupt:
            print(f"videomvs {name}: interrupted", file=sys.stderr)
            return EXIT_INTERRUPTED
    return int(status or 0)


if __name__ == "__main__":
    sys.exit(main())
