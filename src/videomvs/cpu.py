"""What this CPU can do: the one capability probe behind ``--dtype auto``, ``train --amp auto`` and adaptation.

Asked once per process (:func:`cpu_capabilities` is cached). Two facts matter for the networks:

- ``native_bf16``: the CPU has bfloat16 dot-product / matrix instructions (AMX-BF16 or AVX512-BF16). Only then is
  bfloat16 faster than float32 (many times, with ``channels_last`` convolutions); elsewhere bfloat16 is emulated and
  slower than float32.
- ``packed_bf16``: oneDNN's pre-packed bfloat16 convolution (``torch.ops.mkldnn._reorder_convolution_weight``) runs.
  It needs AVX512BW/VL/DQ or AVX-NE-CONVERT; on an AVX2-only CPU (e.g. AMD Zen 3) it raises, and a bfloat16
  network runs plain (unpacked) bfloat16 convolutions instead — correct, but slow.

Tests simulate another CPU by replacing :func:`cpu_capabilities` (``monkeypatch.setattr(videomvs.cpu,
"cpu_capabilities", lambda: CpuCapabilities(...))``); every user calls it through this module.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

FLAGS_THAT_MATTER = ("amx_bf16", "amx_tile", "avx512_bf16", "avx512f", "avx512bw", "avx512vl", "avx512dq",
                     "avx_ne_convert", "avx2", "fma")
"""``/proc/cpuinfo`` flags that decide the fast paths (printed with speed numbers)."""


@dataclass(frozen=True)
class CpuCapabilities:
    """The probe's answer.

    Attributes:
        model_name: ``lscpu``'s model name (``/proc/cpuinfo`` "model name"), or "unknown".
        flags: the :data:`FLAGS_THAT_MATTER` this CPU has, in that order.
        native_bf16: AMX-BF16 or AVX512-BF16 present (bfloat16 is the fast path).
        packed_bf16: oneDNN's pre-packed bfloat16 convolution runs here.
    """

    model_name: str
    flags: tuple[str, ...]
    native_bf16: bool
    packed_bf16: bool

    @property
    def kind(self) -> str:
        """``"AMX"``, ``"AVX512-BF16"``, ``"AVX-512"``, ``"AVX2"`` or ``"other"``: the class of fast path."""
        for flag, name in (("amx_bf16", "AMX"), ("avx512_bf16", "AVX512-BF16"), ("avx512f", "AVX-512"),
                           ("avx2", "AVX2")):
            if flag in self.flags:
                return name
        return "other"

    def describe(self) -> str:
        """One line: model name and the flags that matter, e.g. ``AMD EPYC (avx2 fma)``."""
        return f"{self.model_name} ({' '.join(self.flags) or 'none of ' + ', '.join(FLAGS_THAT_MATTER[:3])})"

    def missing_bf16(self) -> str:
        """The CPU features a native bfloat16 path needs, for messages: ``amx_bf16 or avx512_bf16``."""
        return "amx_bf16 or avx512_bf16"


def read_cpuinfo(path: str = "/proc/cpuinfo") -> tuple[str, set[str]]:
    """(model name, flags) of the first processor listed in ``path`` (``("unknown", set())`` when unreadable)."""
    try:
        with open(path, encoding="ascii", errors="replace") as f:
            text = f.read()
    except OSError:
        return "unknown", set()
    model, flags = "unknown", set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and model == "unknown":
            model = value.strip() or "unknown"
        elif key == "flags" and not flags:
            flags = set(value.split())
    return model, flags


def _packed_bf16_runs() -> bool:
    """True when oneDNN's bfloat16 weight pre-packing works on this CPU (torch's own check of it)."""
    try:
        import torch

        return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def capabilities_from(model: str, flags: set[str], packed_bf16: bool) -> CpuCapabilities:
    """The :class:`CpuCapabilities` of a CPU with this model name and ``/proc/cpuinfo`` flags."""
    have = tuple(f for f in FLAGS_THAT_MATTER if f in flags)
    native = "amx_bf16" in flags or "avx512_bf16" in flags
    return CpuCapabilities(model_name=model, flags=have, native_bf16=native, packed_bf16=packed_bf16)


@functools.lru_cache(maxsize=1)
def _probe() -> CpuCapabilities:
    model, flags = read_cpuinfo()
    return capabilities_from(model, flags, _packed_bf16_runs())


def cpu_capabilities() -> CpuCapabilities:
    """This CPU's :class:`CpuCapabilities` (probed once per process)."""
    return _probe()


def bf16_supported() -> bool:
    """True when this CPU has native bfloat16 instructions (AMX-BF16 or AVX512-BF16): ``--dtype auto`` and
    ``--amp auto`` then choose bfloat16."""
    return cpu_capabilities().native_bf16


def amp_text(amp: str, chosen: str, device_type: str) -> str:
    """How a training precision (``train --amp``, ``adapt --amp``) was chosen, one line for the log.

    Args:
        amp: the option as given (``auto``, ``off``, ``bf16``, ``fp16``).
        chosen: what runs: ``bf16``, ``fp16`` or ``off`` (float32).
        device_type: ``cpu`` or ``cuda``.
    Returns:
        e.g. ``off (--amp auto: this CPU has no native bf16 (…), float32 channels-last is its fast path; …)``.
    """
    caps = cpu_capabilities()
    if device_type == "cpu" and chosen == "bf16" and not caps.native_bf16:
        return (f"{chosen} (--amp {amp}; warning: this CPU has no native bf16, {caps.missing_bf16()} missing: "
                f"{caps.model_name}; bf16 is emulated, several times slower than --amp off)")
    if amp != "auto":
        return f"{chosen} (--amp {amp})"
    if device_type == "cpu":
        why = (f"this CPU has native bf16 ({caps.kind}: {caps.model_name})" if chosen == "bf16" else
               f"this CPU has no native bf16 ({caps.missing_bf16()} missing: {caps.model_name}, {caps.kind}), "
               "float32 channels-last is its fast path")
        return f"{chosen} (--amp auto: {why}; --amp off for float32)"
    return f"{chosen} (--amp auto)"
