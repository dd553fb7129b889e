"""LCD: learned cross-domain descriptors for 2D image patches and 3D point patches.

Data flow: image or cloud -> patch extraction (:mod:`lcd.patches`) -> micro-batcher
-> ONNX session -> unit descriptors -> matching / FAISS -> response.

The numpy-only domain code (cameras, scans, patches, synthetic scenes) lives directly
in this package; ``lcd.training`` (torch), ``lcd.server`` (onnxruntime) and
``lcd.client`` (the SDK) build on it.
"""

__version__ = "0.1.0"

PATCH_SIZE = 64  # pixels, 2D patch side
NUM_POINTS = 1024  # points per 3D patch
RADIUS = 0.15  # metres, half side of the cube around a keypoint
DEPTH_SCALE = 1000.0  # raw depth units per metre of 16-bit depth images (millimetres) unless a request says
