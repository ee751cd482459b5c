"""torch checkpoints -> ONNX models that carry the runtime's contract (``pew-nav export``).

``wrappers`` (what goes into each graph) -> ``onnx_export`` (torch.export-based exporter) ->
``metadata`` (``pew_nav.*`` props) -> ``parity`` (ONNX checks, onnxruntime vs torch, on
``samples``) -> ``quantize`` (static int8) -> ``manifest``; ``pipeline`` strings them together
for one checkpoint and ``cli`` for a directory.
"""
