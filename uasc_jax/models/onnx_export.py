"""The intent ensemble (paper eqs. 7-13) as an ONNX graph with ONNX's own GRU operator.

Input `window` [N, 16, OBS_DIM] of raw o_k (the normalisation is in the graph); outputs `v` [E, N],
`w` [E, N] and `logits` [E, N, 5], member by member, as `ensemble_apply` gives them. flax's GRUCell
is ONNX's GRU with linear_before_reset = 1 (the reset gate multiplies the recurrent term including its
bias): gate order z, r, h; W = input kernels^T, R = recurrent kernels^T, B = [Wb_z, Wb_r, Wb_h, 0, 0, Rb_h].
Needs the `onnx` package (an export-time dependency; the deployment runtime does not).
"""

from __future__ import annotations

import numpy as np

OPSET = 17


def flat_member_params(params: dict, i: int) -> dict:
    """Member i's parameters as {"phi_f/fc1/kernel": array, ..., "gru/ir/kernel": ...} (float32)."""
    out = {}

    def walk(node, path):
        for k, v in node.items():
            name = "gru" if k.startswith("GRUCell") else k
            if isinstance(v, dict):
                walk(v, path + [name])
            else:
                out["/".join(path + [name])] = np.asarray(v[i], np.float32)

    walk(params, [])
    return out


def intent_onnx(params: dict, mean, std, branches, window: int, metadata: dict):
    """onnx.ModelProto of the ensemble. params stacked [E, ...]; branches [(name, (lo, hi))] in the
    model's modality order; metadata: str -> str, stored in the model's metadata_props."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    n_members = int(np.asarray(params["head_v"]["bias"]).shape[0])
    obs_dim = int(np.asarray(mean).shape[0])
    inits, nodes = [], []

    def const(name, arr, dtype=np.float32):
        inits.append(numpy_helper.from_array(np.asarray(arr, dtype), name))
        return name

    def node(op, ins, out, **attrs):
        nodes.append(helper.make_node(op, ins, [out], **attrs))
        return out

    x = node("Div", [node("Sub", ["window", const("mean", mean)], "centred"), const("std", std)], "x")
    node("Transpose", [x], "x_t", perm=[1, 0, 2])  # [W, N, D]: ONNX GRU is sequence-first
    v_out, w_out, l_out = [], [], []
    for i in range(n_members):
        p = flat_member_params(params, i)
        pre = f"m{i}_"
        feats = []
        for name, (lo, hi) in branches:
            e = f"phi_{name[0]}"
            sl = node("Slice", ["x_t", const(pre + e + "_lo", [lo], np.int64), const(pre + e + "_hi", [hi], np.int64),
                                const(pre + e + "_ax", [2], np.int64)], pre + e + "_in")
            h1 = node("Tanh", [node("Add", [node("MatMul", [sl, const(pre + e + "_k1", p[f"{e}/fc1/kernel"])], pre + e + "_m1"),
                                            const(pre + e + "_b1", p[f"{e}/fc1/bias"])], pre + e + "_a1")], pre + e + "_h1")
            h2 = node("Tanh", [node("Add", [node("MatMul", [h1, const(pre + e + "_k2", p[f"{e}/fc2/kernel"])], pre + e + "_m2"),
                                            const(pre + e + "_b2", p[f"{e}/fc2/bias"])], pre + e + "_a2")], pre + e + "_h2")
            feats.append(h2)
        z = node("Concat", feats, pre + "feat", axis=2)
        W = np.concatenate([p["gru/iz/kernel"].T, p["gru/ir/kernel"].T, p["gru/in/kernel"].T])[None]
        R = np.concatenate([p["gru/hz/kernel"].T, p["gru/hr/kernel"].T, p["gru/hn/kernel"].T])[None]
        hdim = R.shape[2]
        B = np.concatenate([p["gru/iz/bias"], p["gru/ir/bias"], p["gru/in/bias"], np.zeros(2 * hdim, np.float32),
                            p["gru/hn/bias"]])[None]
        nodes.append(helper.make_node("GRU", [z, const(pre + "W", W), const(pre + "R", R), const(pre + "B", B)],
                                      ["", pre + "Y_h"], hidden_size=hdim, linear_before_reset=1))
        h = node("Squeeze", [pre + "Y_h", const(pre + "sq0", [0], np.int64)], pre + "h")  # [N, H]
        for head, outs in (("head_v", v_out), ("head_w", w_out), ("head_mu", l_out)):
            y = node("Add", [node("MatMul", [h, const(pre + head + "_k", p[f"{head}/kernel"])], pre + head + "_m"),
                             const(pre + head + "_b", p[f"{head}/bias"])], pre + head)
            if head != "head_mu":
                y = node("Squeeze", [y, const(pre + head + "_ax", [1], np.int64)], pre + head + "_s")
            outs.append(node("Unsqueeze", [y, const(pre + head + "_u", [0], np.int64)], pre + head + "_e"))
    node("Concat", v_out, "v", axis=0)
    node("Concat", w_out, "w", axis=0)
    node("Concat", l_out, "logits", axis=0)
    graph = helper.make_graph(
        nodes, "uasc_intent_ensemble",
        [helper.make_tensor_value_info("window", TensorProto.FLOAT, ["N", window, obs_dim])],
        [helper.make_tensor_value_info("v", TensorProto.FLOAT, [n_members, "N"]),
         helper.make_tensor_value_info("w", TensorProto.FLOAT, [n_members, "N"]),
         helper.make_tensor_value_info("logits", TensorProto.FLOAT, [n_members, "N", 5])],
        inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="uasc_jax")
    model.ir_version = 8
    helper.set_model_props(model, {k: str(v) for k, v in metadata.items()})
    onnx.checker.check_model(model)
    return model
