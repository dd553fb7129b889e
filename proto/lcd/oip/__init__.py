"""The KServe Open Inference Protocol (v2) messages (``inference.proto``); see lcd.server.oip."""
