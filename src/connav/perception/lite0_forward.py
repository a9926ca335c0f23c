"""EfficientNet-Lite0's feature extractor for inference, as plain torch calls on the
library's modules.

``efficientnet_lite_pytorch`` pads every convolution TensorFlow-"SAME" with an explicit
``F.pad`` (a copy of the whole activation), applies batch norm and ReLU6 out of place (two
more): on this project's 2-core CPU those passes cost as much as the convolutions at 224 px.
This forward computes the same function with fewer passes:

* a "SAME" padding that is symmetric (every stride-1 convolution, and a stride-2 one on an
  odd input) goes to the convolution's own ``padding``: the same zeros, no copy; an
  asymmetric one (stride 2 on an even input: one row and column after, none before) is padded
  as the library pads it;
* batch norm in eval mode is a per-channel ``x * scale + shift``
  (``scale = weight / sqrt(running_var + eps)``, ``shift = bias - running_mean * scale``, from
  the module's current buffers), applied in place; ReLU6 clamps in place (the activations are
  fresh tensors that nothing else holds).

Measured at 224 px, batch 32, one thread: 65 -> 34 ms per view; 128 px: 14 -> 8 ms (A B B A,
``docs/benchmarks.md``). The features equal the library's ``extract_features`` to float
rounding (batch norm's sums are grouped differently: max |difference| 4e-5 on activations up
to 6), tested. Inference only: :class:`connav.perception.backbones.EfficientNetLite0` takes
the library's own forward whenever the model trains or autograd records (fine-tuning needs
batch statistics and gradients).
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F


def same_conv(conv: Any, x: torch.Tensor) -> torch.Tensor:
    """``conv`` (a library ``Conv2d...SamePadding``) on ``x`` with TensorFlow "SAME" padding:
    output size ``ceil(input / stride)``, the extra row/column of an odd padding after."""
    ih, iw = x.shape[-2:]
    kh, kw = conv.weight.shape[-2:]
    sh, sw = conv.stride
    dh, dw = conv.dilation
    ph = max((math.ceil(ih / sh) - 1) * sh + (kh - 1) * dh + 1 - ih, 0)
    pw = max((math.ceil(iw / sw) - 1) * sw + (kw - 1) * dw + 1 - iw, 0)
    if ph % 2 == 0 and pw % 2 == 0:
        return F.conv2d(
            x, conv.weight, conv.bias, conv.stride, (ph // 2, pw // 2), conv.dilation, conv.groups
        )
    x = F.pad(x, [pw // 2, pw - pw // 2, ph // 2, ph - ph // 2])
    return F.conv2d(x, conv.weight, conv.bias, conv.stride, 0, conv.dilation, conv.groups)


def _bn(bn: Any, x: torch.Tensor) -> torch.Tensor:
    """Eval-mode batch norm of ``x`` in place: a per-channel scale and shift."""
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    shift = bn.bias - bn.running_mean * scale
    return x.mul_(scale.view(1, -1, 1, 1)).add_(shift.view(1, -1, 1, 1))


def lite0_features(model: Any, x: torch.Tensor) -> torch.Tensor:
    """``model.extract_features(x)`` of an ``efficientnet_lite_pytorch.EfficientNet`` in eval
    mode (ReLU6, no squeeze-excitation: the Lite variants), with fewer passes (module
    docstring); for inference only (under ``torch.inference_mode()`` or ``no_grad``)."""
    if not isinstance(model._swish, torch.nn.ReLU6) or any(b.has_se for b in model._blocks):
        raise ValueError(
            "lite0_features runs the Lite variants only (ReLU6, no squeeze-excitation)"
        )
    x = _bn(model._bn0, same_conv(model._conv_stem, x)).clamp_(0.0, 6.0)
    for block in model._blocks:
        args = block._block_args
        inputs = x
        if args.expand_ratio != 1:
            x = _bn(block._bn0, same_conv(block._expand_conv, x)).clamp_(0.0, 6.0)
        x = _bn(block._bn1, same_conv(block._depthwise_conv, x)).clamp_(0.0, 6.0)
        x = _bn(block._bn2, same_conv(block._project_conv, x))
        if args.id_skip and args.stride == 1 and args.input_filters == args.output_filters:
            x = x + inputs
    return _bn(model._bn1, same_conv(model._conv_head, x)).clamp_(0.0, 6.0)
