"""A network's weights back from its exported ONNX file.

The exporter (export/completion.py) keeps every parameter as an initializer under its `state_dict` name, so the
torch module can be rebuilt from a shipped file alone: the benchmark does it where the training checkpoint is
absent, and training warm-starts from a shipped model this way (`init_from = "models/s2unet.onnx"`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def state_dict_from_onnx(onnx_path: str | Path, template: dict[str, Any]) -> dict[str, np.ndarray]:
    """The ONNX initializers as arrays keyed like the torch `template` state dict (name -> tensor).

    The exporter keeps parameter names but stores identical initializers once: a duplicate (e.g. a second
    zero-initialised attention `gamma`) becomes an `Identity` node from the kept initializer to the duplicate's
    name, and some values become `Constant` nodes; both are followed here.
    """
    import onnx
    from onnx import numpy_helper

    graph = onnx.load(str(onnx_path)).graph
    values = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    for node in graph.node:  # graph order: an Identity's input is defined before it
        if node.op_type == "Identity" and node.input[0] in values:
            values[node.output[0]] = values[node.input[0]]
        elif node.op_type == "Constant" and node.attribute and node.attribute[0].name == "value":
            values[node.output[0]] = numpy_helper.to_array(node.attribute[0].t)
    out = {k: values[k] for k, t in template.items() if k in values and values[k].shape == tuple(t.shape)}
    missing = sorted(set(template) - set(out))
    if missing:
        raise ValueError(f"onnx_path: no initializer of the right shape in {onnx_path} for {missing}")
    return out
