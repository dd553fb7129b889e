"""The KServe Open Inference Protocol (v2) beside the LCD API: the bundle's four graphs, bare.

- :mod:`.core`: the model table (names, versions, tensor metadata) and the checks of
  one inference call, shared by both transports; inference itself is
  :meth:`lcd.server.service.Service.run_graph` (the same batchers, deadlines and limits
  as every other endpoint);
- :mod:`.rest`: ``/v2/...`` (JSON tensors and the binary tensor data extension);
- :mod:`.grpc_api`: ``inference.GRPCInferenceService`` on the gRPC port.

Models are the graph names (``patch_encoder``, ``point_encoder``, ``patch_decoder``,
``point_decoder``); each has one version, the bundle's name (``lcd-d256``). A request
naming no version gets it; another version is NOT_FOUND.
"""
