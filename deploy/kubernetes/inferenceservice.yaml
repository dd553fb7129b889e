# KServe serving the bare encoders and decoders on NVIDIA Triton: the model repository that
#   lcd export triton --model models/lcd-d256 --out model_repository/
# writes (models patch_encoder, patch_decoder, point_encoder, point_decoder; version 1).
# Copy that folder to object storage (or a PVC: pvc://<claim>/<path>) and set storageUri.
# KServe picks its Triton ServingRuntime (kserve-tritonserver) for modelFormat triton; the
# Open Inference Protocol (v2) is served over REST, tritonclient calls it as it calls Triton.
apiVersion: serving.kserve.io/v1beta1
kind: InferenceService
metadata:
  name: lcd-encoders
  labels:
    app.kubernetes.io/name: lcd
    app.kubernetes.io/component: triton
spec:
  predictor:
    minReplicas: 1
    maxReplicas: 4
    model:
      modelFormat:
        name: triton
      protocolVersion: v2
      storageUri: "s3://CHANGE-ME/lcd/model_repository"    # REPLACE: where the repository was copied
      resources:
        requests:
          cpu: "2"
          memory: 2Gi
        limits:
          cpu: "2"
          memory: 4Gi
