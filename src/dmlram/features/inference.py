"""How a frozen backbone runs fast for inference, and what this machine is.

Each step keeps the plain fp32 eager model's numbers (tests/test_inference.py checks every one
on the same frames: cosine >= 0.9999 per embedding in fp32, >= 0.99 in bf16). Measured with
bench/featurize.py; the numbers and the CPU they came from are in README ("Featurize speed"):

- BatchNorm folded into the convolution before it (ResNet-50, EfficientNet-Lite0): a frozen BN
  is an affine map per channel, so it becomes the conv's weight and bias. It paid 15% (ResNet)
  and 50% (EfficientNet) at 224 on a 2-core AVX-512 Xeon, fp32.
- channels-last input and weights for the convnets (oneDNN's conv kernels are NHWC).
- ViT keeps nn.MultiheadAttention's native inference fast path: measured against
  `scaled_dot_product_attention` (the path with the fast path off) it was 5% faster in fp32.
- torch.compile (inductor with freezing: weights prepacked, conv+add+relu fused) only where it
  was measured to pay, ResNet-50 (x1.5 over the folded eager model), and only for runs big
  enough to repay its compile time (`should_compile`). It did not pay for VGG16 (already at
  the matmul peak), ViT (no change) or EfficientNet (slower than folded eager).
"""

from __future__ import annotations

import functools
import logging
import platform
from collections.abc import Callable
from pathlib import Path

import torch
from torch import fx, nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

log = logging.getLogger(__name__)

# Which architectures torch.compile was measured to speed up is each one's `compile_pays`
# (backbones.SPECS; see the module docstring). Compile costs ~30-55 s on 2 cores (warm/cold inductor cache) and saves ~0.0055 s per GFLOP of
# ResNet work (61 -> 92 GFLOP/s): it pays off from ~10 TFLOP of embedding work, i.e. ~1,200
# frames at 224 px or ~15,000 at 64 px. Below that the eager model is faster end to end.
COMPILE_BREAK_EVEN_GFLOP = 10_000.0


class _ConvBnLeaves(fx.Tracer):
    """Trace to the granularity of convs and norms, whatever library defines them (timm's
    Conv2dSame and BatchNormAct2d subclass torch's)."""

    def is_leaf_module(self, m: nn.Module, qualname: str) -> bool:
        return isinstance(m, (nn.Conv2d, nn.BatchNorm2d)) or super().is_leaf_module(m, qualname)


def _after_norm(bn: nn.BatchNorm2d) -> nn.Module:
    """What a norm module does after normalising: timm's BatchNormAct2d applies drop and act."""
    parts = [m for m in (getattr(bn, "drop", None), getattr(bn, "act", None))
             if m is not None and not isinstance(m, nn.Identity)]
    return nn.Sequential(*parts) if parts else nn.Identity()


def _replace(root: nn.Module, qualname: str, module: nn.Module) -> None:
    parent, _, name = qualname.rpartition(".")
    setattr(root.get_submodule(parent) if parent else root, name, module)


def fold_batchnorm(model: nn.Module) -> tuple[nn.Module, int]:
    """Fold every eval-mode BatchNorm2d whose input is a Conv2d used by nothing else into that
    conv. Returns the rewritten model (a GraphModule) and how many were folded; a model with
    none, or one torch.fx cannot trace, comes back unchanged with 0."""
    try:
        gm = fx.GraphModule(model, _ConvBnLeaves().trace(model))
    except Exception as exc:  # not traceable: the plain model is still correct
        log.info("batchnorm folding skipped: %s cannot be traced (%s)", type(model).__name__, type(exc).__name__)
        return model, 0
    modules = dict(gm.named_modules())
    folded = 0
    for node in gm.graph.nodes:
        if node.op != "call_module" or not isinstance(modules[node.target], nn.BatchNorm2d):
            continue
        conv = node.args[0]
        if not (isinstance(conv, fx.Node) and conv.op == "call_module"
                and isinstance(modules[conv.target], nn.Conv2d) and len(conv.users) == 1):
            continue
        bn = modules[node.target]
        _replace(gm, conv.target, fuse_conv_bn_eval(modules[conv.target], bn))
        _replace(gm, node.target, _after_norm(bn))
        folded += 1
    if not folded:
        return model, 0
    gm.recompile()
    return gm.eval().requires_grad_(False), folded


def compile_available() -> tuple[bool, str]:
    """Whether torch.compile can run here (inductor needs a C++ compiler on the CPU)."""
    import shutil

    if not hasattr(torch, "compile"):
        return False, f"torch {torch.__version__} has no torch.compile"
    if platform.system() == "Windows":
        return False, "torch.compile's inductor backend is not supported on Windows"
    if not any(shutil.which(c) for c in ("g++", "c++", "clang++")):
        return False, "no C++ compiler (g++/clang++) on PATH for inductor"
    return True, "available"


def should_compile(arch: str, requested: str, work_gflop: Callable[[], float]) -> tuple[bool, str]:
    """Whether to torch.compile this backbone for a run of `work_gflop()` GFLOP, and why (the
    work is counted only when the decision turns on it: counting costs a forward pass)."""
    if requested == "never":
        return False, "image.compile: never"
    ok, why = compile_available()
    if not ok:
        if requested == "always":
            log.warning("image.compile: always, but %s; running eager", why)
        return False, why
    if requested == "always":
        return True, "image.compile: always"
    from dmlram.features.backbones import SPECS

    if not SPECS[arch].compile_pays:
        return False, f"torch.compile was not measured to speed up {arch}"
    work = work_gflop()
    if work < COMPILE_BREAK_EVEN_GFLOP:
        return False, (f"{work / 1e3:.1f} TFLOP of work is below the {COMPILE_BREAK_EVEN_GFLOP / 1e3:.0f} "
                       "TFLOP at which compile time pays off")
    return True, f"{work / 1e3:.1f} TFLOP of work repays the compile time"


def compile_frozen(model: nn.Module) -> nn.Module:
    """torch.compile with inductor's freezing (constant weights folded and prepacked); shapes are
    static, so the caller feeds full batches only (`BatchRunner` pads the last one)."""
    import torch._inductor.config as inductor_config

    inductor_config.freezing = True
    return torch.compile(model, dynamic=False)


class BatchRunner:
    """Run a model on batches; a compiled model always sees `batch_size` rows (the last batch is
    padded and the padding dropped), so it compiles once."""

    def __init__(self, model: nn.Module, batch_size: int, memory_format: torch.memory_format):
        self.model = model
        self.batch_size = batch_size
        self.memory_format = memory_format

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        n = x.shape[0]
        if n > self.batch_size:
            return torch.cat([self(x[i:i + self.batch_size]) for i in range(0, n, self.batch_size)])
        if n < self.batch_size:
            x = torch.cat([x, x.new_zeros((self.batch_size - n, *x.shape[1:]))])
        return self.model(x.contiguous(memory_format=self.memory_format))[:n]


def forward_gflop(model: nn.Module, x: torch.Tensor) -> float:
    """GFLOP of one forward pass per row of `x`, as torch counts them. MultiheadAttention's fast
    path is one fused op the counter does not see (it undercounts ViT-B/16 by a third), so it is
    switched off while counting."""
    from torch.utils.flop_counter import FlopCounterMode

    fastpath = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)
    try:
        with FlopCounterMode(display=False) as counter, torch.inference_mode():
            model(x)
    finally:
        torch.backends.mha.set_fastpath_enabled(fastpath)
    return counter.get_total_flops() / 1e9 / x.shape[0]


def isa() -> str:
    """The widest matrix instructions torch uses here: amx | avx512_bf16 | avx512 | avx2 | default."""
    cpu = torch.cpu
    if getattr(cpu, "_is_amx_tile_supported", lambda: False)():
        return "amx"
    if getattr(cpu, "_is_avx512_bf16_supported", lambda: False)():
        return "avx512_bf16"
    capability = torch.backends.cpu.get_cpu_capability().lower()
    return capability if capability in ("avx512", "avx2") else "default"


@functools.cache
def cpu_model() -> str:
    """The CPU's model name, as lscpu prints it."""
    info = Path("/proc/cpuinfo")
    if info.is_file():
        for line in info.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def hardware(device: torch.device) -> str:
    """What a device is, for the record beside the numbers it produced: the GPU's name, or the
    CPU's model and its widest matrix instructions."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"{cpu_model()} ({isa()})"
