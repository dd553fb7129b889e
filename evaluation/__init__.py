"""``lcd eval``: the evaluations of a model bundle, run as the service runs it (ONNX, the same pipelines).

One module per evaluation (``matching``, ``image_matching``, ``registration``, ``localization``,
``depth``, ``place``), each a library function and a ``main(args)``; ``common`` holds their
tables, JSON and plots. Needs the ``server`` extra (onnxruntime, FAISS, OpenCV), not torch.
"""
