"""TFLite flatbuffer -> ONNX graph, for the MediaPipe networks facemorph runs.

A small, exact translator for the operators MediaPipe's face models use (convolutions, PReLU,
pooling, padding, element-wise arithmetic, reductions, slicing, reshapes). It exists because the
general converter (tflite2onnx) cannot read MediaPipe's current models, whose weights are float16
behind DEQUANTIZE, and because onnxruntime runs its own PReLU slowly (see :func:`_prelu`).

Layout. TFLite tensors are NHWC; ONNX convolutions are NCHW. Every tensor carries a layout tag:
``"nchw"`` for 4-D activations that flow from the image input or from a convolution, ``"native"``
(TFLite's own axis order) for everything else. Layout-aware operators (convolution, pooling,
padding, element-wise arithmetic, activations, concatenation) keep NCHW; any other operator gets its
input transposed back to native order first. Graph inputs of rank 4 are NCHW float32 (the caller
feeds ``(1, 3, H, W)``), or with ``image_input=(scale, offset)`` the image itself: ``(1, H, W, 3)``
uint8 RGB, cast, scaled (``x * scale + offset``) and transposed inside the graph, where the runtime
does it faster than numpy would outside. Graph outputs are native, with TFLite's shapes.

Float16 weights are widened to float32 once (DEQUANTIZE of a constant is folded), so the ONNX model
is plain float32. The output is deterministic: tensor names are ``t<index>`` in flatbuffer order,
initialisers appear in operator order, and the IR and opset versions are fixed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

#: The ONNX opset and IR version written (fixed, so the bytes do not depend on the onnx package).
OPSET = 18
IR_VERSION = 8

# NHWC axis -> NCHW axis
_TO_NCHW_AXIS = {0: 0, 1: 2, 2: 3, 3: 1}
_NHWC_TO_NCHW = (0, 3, 1, 2)
_NCHW_TO_NHWC = (0, 2, 3, 1)

_ACTIVATIONS = {0: None, 1: "Relu", 3: "Relu6"}
_UNARY = {"RELU": "Relu", "LOGISTIC": "Sigmoid", "NEG": "Neg", "SQRT": "Sqrt", "TANH": "Tanh", "ABS": "Abs",
          "EXP": "Exp"}
_BINARY = {"ADD": "Add", "SUB": "Sub", "MUL": "Mul", "DIV": "Div", "MAXIMUM": "Max", "MINIMUM": "Min"}


class ConversionError(ValueError):
    """The flatbuffer uses something this translator does not handle (named in the message)."""


@dataclass
class _Tensor:
    name: str
    shape: tuple[int, ...]
    layout: str = "native"
    const: NDArray | None = None


@dataclass
class _Graph:
    """The ONNX graph being built: nodes, initialisers and the per-tensor layout bookkeeping."""

    nodes: list = field(default_factory=list)
    initializers: list = field(default_factory=list)
    tensors: dict[int, _Tensor] = field(default_factory=dict)
    prelu: str = "relu-sum"
    _counter: int = 0
    _native_cache: dict[str, str] = field(default_factory=dict)

    def fresh(self, stem: str) -> str:
        self._counter += 1
        return f"{stem}_{self._counter}"

    def constant(self, value: NDArray, stem: str = "c") -> str:
        from onnx import numpy_helper

        name = self.fresh(stem)
        self.initializers.append(numpy_helper.from_array(np.ascontiguousarray(value), name))
        return name

    def node(self, op: str, inputs: list[str], outputs: list[str] | None = None, **attrs) -> str:
        from onnx import helper

        outputs = outputs or [self.fresh(op.lower())]
        self.nodes.append(helper.make_node(op, inputs, outputs, **attrs))
        return outputs[0]

    def native(self, t: _Tensor) -> str:
        """The tensor's ONNX name in TFLite's own axis order (a transpose is added once if needed)."""
        if t.const is not None:
            return self.constant(t.const.astype(np.float32) if t.const.dtype.kind == "f" else t.const)
        if t.layout == "native":
            return t.name
        if t.name not in self._native_cache:
            self._native_cache[t.name] = self.node("Transpose", [t.name], perm=list(_NCHW_TO_NHWC))
        return self._native_cache[t.name]

    def nchw(self, t: _Tensor) -> str:
        """The tensor's ONNX name in NCHW order (4-D only)."""
        if t.const is not None:
            return self.constant(_const_to_nchw(t.const))
        if t.layout == "nchw":
            return t.name
        if len(t.shape) != 4:
            raise ConversionError(f"tensor {t.name}: expected rank 4 for an NCHW operator, got shape {t.shape}")
        return self.node("Transpose", [t.name], perm=list(_NHWC_TO_NCHW))


def _const_to_nchw(value: NDArray) -> NDArray:
    """A constant broadcast against NHWC tensors, rewritten to broadcast against NCHW ones."""
    v = np.asarray(value)
    if v.ndim == 0:
        return v.astype(np.float32) if v.dtype.kind == "f" else v
    v = v.reshape((1,) * (4 - v.ndim) + v.shape) if v.ndim < 4 else v
    v = v.transpose(_NHWC_TO_NCHW)
    return v.astype(np.float32) if v.dtype.kind == "f" else v


def _same_pads(size: int, kernel: int, stride: int, dilation: int = 1) -> tuple[int, int]:
    """TensorFlow's SAME padding for one spatial axis: (begin, end), the extra pixel at the end."""
    out = -(-size // stride)
    eff = (kernel - 1) * dilation + 1
    total = max((out - 1) * stride + eff - size, 0)
    return total // 2, total - total // 2


def _builtin_name(model, op, names: dict[int, str]) -> str:
    code = model.OperatorCodes(op.OpcodeIndex())
    value = max(code.BuiltinCode(), code.DeprecatedBuiltinCode())
    name = names.get(value)
    if name is None or name == "CUSTOM":
        custom = code.CustomCode()
        raise ConversionError(f"operator {value} ({custom.decode() if custom else 'unknown'}) is not supported")
    return name


def _options(op, cls):
    table = op.BuiltinOptions()
    if table is None:
        return None
    opts = cls()
    opts.Init(table.Bytes, table.Pos)
    return opts


def _tensor_value(model, graph, index: int) -> NDArray | None:
    """A constant tensor's value (float16 widened later by DEQUANTIZE), or None."""
    import tflite

    t = graph.Tensors(index)
    buf = model.Buffers(t.Buffer())
    if buf is None or buf.DataLength() == 0:
        return None
    dtypes = {tflite.TensorType.FLOAT32: np.float32, tflite.TensorType.FLOAT16: np.float16,
              tflite.TensorType.INT32: np.int32, tflite.TensorType.INT64: np.int64}
    if t.Type() not in dtypes:
        raise ConversionError(f"tensor {t.Name().decode()}: constant type {t.Type()} is not supported")
    shape = tuple(int(s) for s in t.ShapeAsNumpy()) if t.ShapeLength() else ()
    return np.frombuffer(buf.DataAsNumpy().tobytes(), dtypes[t.Type()]).reshape(shape).copy()


def convert(tflite_bytes: bytes, prelu: str = "relu-sum", image_input: tuple[float, float] | None = None):
    """Translate one TFLite model to an ``onnx.ModelProto``.

    Parameters
    ----------
    tflite_bytes
        The flatbuffer.
    image_input
        ``(scale, offset)``: the rank-4 input becomes a ``(1, H, W, 3)`` uint8 image, normalised in the
        graph as ``x * scale + offset`` (the network's own input range); None: NCHW float32 input.
    prelu
        ``"relu-sum"`` (default): PReLU as ``alpha * x + (1 - alpha) * relu(x)``, which onnxruntime
        fuses into its blocked-layout convolutions (3x faster than its own PRelu kernel on the face
        mesh network, onnxruntime 1.27-1.32); ``"native"``: ONNX ``PRelu``.

    Returns
    -------
    onnx.ModelProto
        Float32, inputs NCHW for rank 4, outputs in TFLite's shapes.
    """
    import tflite
    from onnx import TensorProto, helper

    if prelu not in ("relu-sum", "native"):
        raise ValueError(f"prelu: expected 'relu-sum' or 'native', got {prelu!r}")
    model = tflite.Model.GetRootAsModel(tflite_bytes, 0)
    if model.SubgraphsLength() != 1:
        raise ConversionError(f"expected one subgraph, got {model.SubgraphsLength()}")
    sub = model.Subgraphs(0)
    op_names = {v: k for k, v in vars(tflite.BuiltinOperator).items() if not k.startswith("_")}
    g = _Graph(prelu=prelu)
    for i in range(sub.TensorsLength()):
        t = sub.Tensors(i)
        shape = tuple(int(s) for s in t.ShapeAsNumpy()) if t.ShapeLength() else ()
        g.tensors[i] = _Tensor(f"t{i}", shape, const=_tensor_value(model, sub, i))

    inputs = []
    for k in range(sub.InputsLength()):
        t = g.tensors[sub.Inputs(k)]
        name = "input" if sub.InputsLength() == 1 else f"input_{k}"
        if len(t.shape) == 4 and image_input is not None:
            scale, offset = image_input
            inputs.append(helper.make_tensor_value_info(name, TensorProto.UINT8, list(t.shape)))
            x = g.node("Cast", [name], to=TensorProto.FLOAT)
            x = g.node("Mul", [x, g.constant(np.float32(scale))])
            if offset:
                x = g.node("Add", [x, g.constant(np.float32(offset))])
            t.name, t.layout = g.node("Transpose", [x], perm=list(_NHWC_TO_NCHW)), "nchw"
            continue
        t.layout = "nchw" if len(t.shape) == 4 else "native"
        shape = [t.shape[i] for i in _NHWC_TO_NCHW] if t.layout == "nchw" else list(t.shape)
        t.name = name
        inputs.append(helper.make_tensor_value_info(t.name, TensorProto.FLOAT, shape))

    for j in range(sub.OperatorsLength()):
        op = sub.Operators(j)
        kind = _builtin_name(model, op, op_names)
        ins = [g.tensors[op.Inputs(k)] if op.Inputs(k) >= 0 else None for k in range(op.InputsLength())]
        out = g.tensors[op.Outputs(0)]
        _translate(g, kind, op, ins, out)

    outputs = []
    for k in range(sub.OutputsLength()):
        t = g.tensors[sub.Outputs(k)]
        name = sub.Tensors(sub.Outputs(k)).Name().decode()
        g.node("Identity", [g.native(t)], [name])
        outputs.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, list(t.shape)))

    graph = helper.make_graph(g.nodes, "facemorph", inputs, outputs, g.initializers)
    onnx_model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                                   producer_name="facemorph.models.convert", producer_version="1")
    onnx_model.ir_version = IR_VERSION
    return onnx_model


def _fused(g: _Graph, name: str, activation: int) -> str:
    if activation not in _ACTIVATIONS:
        raise ConversionError(f"fused activation {activation} is not supported")
    act = _ACTIVATIONS[activation]
    if act == "Relu":
        return g.node("Relu", [name])
    if act == "Relu6":
        return g.node("Clip", [name, g.constant(np.float32(0.0)), g.constant(np.float32(6.0))])
    return name


def _set(out: _Tensor, name: str, layout: str) -> None:
    out.name, out.layout, out.const = name, layout, None


def _translate(g: _Graph, kind: str, op, ins: list[_Tensor | None], out: _Tensor) -> None:
    import tflite

    if kind == "DEQUANTIZE":
        if ins[0].const is None:
            raise ConversionError("DEQUANTIZE of a non-constant tensor is not supported")
        out.const = ins[0].const.astype(np.float32)
        return
    if all(t is None or t.const is not None for t in ins) and kind in ("RESHAPE",):
        out.const = ins[0].const.reshape(out.shape)
        return

    if kind in ("CONV_2D", "DEPTHWISE_CONV_2D"):
        x, w, b = ins[0], ins[1], ins[2] if len(ins) > 2 else None
        if w.const is None:
            raise ConversionError(f"{kind}: weights must be constant")
        conv = kind == "CONV_2D"
        o = _options(op, tflite.Conv2DOptions if conv else tflite.DepthwiseConv2DOptions)
        weights = w.const.astype(np.float32)
        kh, kw = weights.shape[1], weights.shape[2]
        sh, sw = o.StrideH(), o.StrideW()
        dh, dw = o.DilationHFactor(), o.DilationWFactor()
        if conv and kh == kw == 1 and sh == sw == 1 and x.layout == "native":
            # a 1x1 convolution on a non-image tensor is a matrix product over the last axis
            y = g.node("MatMul", [g.native(x), g.constant(weights[:, 0, 0, :].T.copy())])
            if b is not None:
                y = g.node("Add", [y, g.constant(b.const.astype(np.float32))])
            _set(out, _fused(g, y, o.FusedActivationFunction()), "native")
            return
        cin = x.shape[3]
        if conv:
            onnx_w = weights.transpose(0, 3, 1, 2)  # OHWI -> OIHW
            group = 1
        else:
            onnx_w = weights.transpose(3, 0, 1, 2)  # 1HW(C*m) -> (C*m)1HW
            group = cin
        pads = [0, 0, 0, 0]
        if o.Padding() == tflite.Padding.SAME:
            ph, pw = _same_pads(x.shape[1], kh, sh, dh), _same_pads(x.shape[2], kw, sw, dw)
            pads = [ph[0], pw[0], ph[1], pw[1]]
        args = [g.nchw(x), g.constant(onnx_w)]
        if b is not None:
            args.append(g.constant(b.const.astype(np.float32)))
        y = g.node("Conv", args, kernel_shape=[kh, kw], strides=[sh, sw], dilations=[dh, dw], pads=pads,
                   group=group)
        _set(out, _fused(g, y, o.FusedActivationFunction()), "nchw")
        return

    if kind in ("MAX_POOL_2D", "AVERAGE_POOL_2D"):
        o = _options(op, tflite.Pool2DOptions)
        x = ins[0]
        kh, kw, sh, sw = o.FilterHeight(), o.FilterWidth(), o.StrideH(), o.StrideW()
        pads = [0, 0, 0, 0]
        if o.Padding() == tflite.Padding.SAME:
            ph, pw = _same_pads(x.shape[1], kh, sh), _same_pads(x.shape[2], kw, sw)
            pads = [ph[0], pw[0], ph[1], pw[1]]
        attrs = {"kernel_shape": [kh, kw], "strides": [sh, sw], "pads": pads}
        if kind == "AVERAGE_POOL_2D":
            attrs["count_include_pad"] = 0
        y = g.node("MaxPool" if kind == "MAX_POOL_2D" else "AveragePool", [g.nchw(x)], **attrs)
        _set(out, _fused(g, y, o.FusedActivationFunction()), "nchw")
        return

    if kind == "PAD":
        x, p = ins[0], ins[1]
        if p.const is None:
            raise ConversionError("PAD: paddings must be constant")
        pad = p.const.astype(np.int64)
        if x.layout == "nchw":
            pad = pad[list(_NHWC_TO_NCHW)]
            src = g.nchw(x)
        else:
            src = g.native(x)
        onnx_pads = np.concatenate([pad[:, 0], pad[:, 1]]).astype(np.int64)
        y = g.node("Pad", [src, g.constant(onnx_pads), g.constant(np.float32(0.0))], mode="constant")
        _set(out, y, x.layout if x.layout == "nchw" else "native")
        return

    if kind == "PRELU":
        x, alpha = ins
        if alpha.const is None:
            raise ConversionError("PRELU: alpha must be constant")
        layout = x.layout
        src = g.nchw(x) if layout == "nchw" else g.native(x)
        a = alpha.const.astype(np.float32)
        a = _const_to_nchw(a) if layout == "nchw" else a
        _set(out, _prelu(g, src, a), layout)
        return

    if kind in _UNARY or kind == "RSQRT":
        x = ins[0]
        src = g.nchw(x) if x.layout == "nchw" else g.native(x)
        if kind == "RSQRT":
            y = g.node("Reciprocal", [g.node("Sqrt", [src])])
        else:
            y = g.node(_UNARY[kind], [src])
        _set(out, y, x.layout)
        return

    if kind in _BINARY or kind == "SQUARED_DIFFERENCE":
        a, b = ins
        dynamic = [t for t in (a, b) if t.const is None]
        layout = "nchw" if any(t.layout == "nchw" for t in dynamic) and all(
            len(t.shape) == 4 for t in dynamic) else "native"
        get = g.nchw if layout == "nchw" else g.native
        if kind == "SQUARED_DIFFERENCE":
            d = g.node("Sub", [get(a), get(b)])
            y = g.node("Mul", [d, d])
        else:
            y = g.node(_BINARY[kind], [get(a), get(b)])
            opts_cls = {"ADD": tflite.AddOptions, "SUB": tflite.SubOptions, "MUL": tflite.MulOptions,
                        "DIV": tflite.DivOptions}.get(kind)
            o = _options(op, opts_cls) if opts_cls else None
            if o is not None:
                y = _fused(g, y, o.FusedActivationFunction())
        _set(out, y, layout)
        return

    if kind == "CONCATENATION":
        o = _options(op, tflite.ConcatenationOptions)
        axis = o.Axis() % len(out.shape)
        dynamic = [t for t in ins if t.const is None]
        nchw = len(out.shape) == 4 and all(t.layout == "nchw" for t in dynamic)
        parts = [g.nchw(t) if nchw else g.native(t) for t in ins]
        y = g.node("Concat", parts, axis=_TO_NCHW_AXIS[axis] if nchw else axis)
        _set(out, _fused(g, y, o.FusedActivationFunction()), "nchw" if nchw else "native")
        return

    if kind == "RESHAPE":
        y = g.node("Reshape", [g.native(ins[0]), g.constant(np.array(out.shape, np.int64))])
        _set(out, y, "native")
        return

    if kind in ("MEAN", "SUM"):
        x, axes = ins
        o = _options(op, tflite.ReducerOptions)
        keep = int(bool(o.KeepDims())) if o is not None else 0
        ax = np.atleast_1d(axes.const).astype(np.int64) % len(x.shape)
        y = g.node("ReduceMean" if kind == "MEAN" else "ReduceSum", [g.native(x), g.constant(ax)], keepdims=keep)
        _set(out, y, "native")
        return

    if kind == "TRANSPOSE":
        perm = [int(p) for p in ins[1].const]
        _set(out, g.node("Transpose", [g.native(ins[0])], perm=perm), "native")
        return

    if kind == "STRIDED_SLICE":
        _strided_slice(g, op, ins, out)
        return

    raise ConversionError(f"operator {kind} is not supported")


def _prelu(g: _Graph, x: str, alpha: NDArray[np.float32]) -> str:
    """PReLU. onnxruntime 1.27-1.32 runs its PRelu kernel ~8x slower than 1.26 did, and the kernel
    forces a layout round trip around every convolution. ``alpha * x + (1 - alpha) * relu(x)`` is
    the same function for any alpha, and onnxruntime folds its Relu, Mul and Add into the blocked
    (NCHWc) convolutions: 1.4 ms instead of 4.0 ms for the face mesh network on one core."""
    if g.prelu == "native":
        return g.node("PRelu", [x, g.constant(alpha)])
    scaled = g.node("Mul", [x, g.constant(alpha)])
    rest = g.node("Mul", [g.node("Relu", [x]), g.constant((1.0 - alpha).astype(np.float32))])
    return g.node("Add", [scaled, rest])


def _strided_slice(g: _Graph, op, ins: list[_Tensor], out: _Tensor) -> None:
    import tflite

    x, begin, end, strides = ins
    o = _options(op, tflite.StridedSliceOptions)
    if o.EllipsisMask() or o.NewAxisMask():
        raise ConversionError("STRIDED_SLICE: ellipsis and new-axis masks are not supported")
    rank = len(x.shape)
    b = begin.const.astype(np.int64).copy()
    e = end.const.astype(np.int64).copy()
    s = strides.const.astype(np.int64)
    big = np.iinfo(np.int64).max
    for axis in range(rank):
        if o.BeginMask() >> axis & 1:
            b[axis] = 0 if s[axis] > 0 else big
        if o.EndMask() >> axis & 1:
            e[axis] = big if s[axis] > 0 else -big
        if o.ShrinkAxisMask() >> axis & 1:
            e[axis] = b[axis] + 1 if b[axis] != -1 else big
    y = g.node("Slice", [g.native(x), g.constant(b), g.constant(e), g.constant(np.arange(rank, dtype=np.int64)),
                         g.constant(s)])
    shrink = [axis for axis in range(rank) if o.ShrinkAxisMask() >> axis & 1]
    if shrink:
        y = g.node("Squeeze", [y, g.constant(np.array(shrink, np.int64))])
    _set(out, y, "native")


def to_onnx_bytes(tflite_bytes: bytes, prelu: str = "relu-sum",
                  image_input: tuple[float, float] | None = None) -> bytes:
    """:func:`convert`, serialised deterministically."""
    return convert(tflite_bytes, prelu, image_input).SerializeToString(deterministic=True)
