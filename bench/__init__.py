"""End-to-end benchmark of the completion service: `python -m bench [--quick]`.

One run starts a real uvicorn server on 127.0.0.1 with the shipped models, measures POST /complete latency and
throughput at several client counts, input sizes and body formats, measures the model alone (ONNX Runtime vs
PyTorch eager on the same S2U-Net, and the full CompletionPipeline), computes the ratios of issue 4's targets from
that one run and writes `docs/results/bench.json` and `docs/performance.md`.

Modules: `stats` (percentiles, summaries), `targets` (ratios and met/missed), `report` (machine description and
markdown), `clouds` (the synthetic input), `server` (the uvicorn subprocess, serving a socket
bound before it starts: `_server_process`), `load` (HTTP clients), `model`
(model-only timings), `_cli` (argument checks), `__main__` (the command line). Further commands: `python -m
bench.scene` (POST /reconstruct-scene latency and memory), `python -m bench.soak` (bad input under load and the
server's memory), `python -m bench.fuzz` (damaged files and requests through the readers and the app), `python -m
bench.memory` (peak memory of one completion request), `python -m bench.decode` (request-body decoding alone, by
format), `python -m bench.protocol` (the Open Inference Protocol route against /complete), `python -m
bench.isolated` (ONNX Runtime vs eager, each in a process of its own), `python -m bench.layout` (the eager module
written channels-last), `python -m bench.ort_profile` (ONNX Runtime's profiler by op type), `python -m bench.synth`
(the synthetic data engine per example), and `bench.gemm`, `bench.completion_width`, `bench.mesh_band` (single
measurements quoted in the docs).
"""
