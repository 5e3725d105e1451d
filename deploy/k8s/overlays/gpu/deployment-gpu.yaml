apiVersion: apps/v1
kind: Deployment
metadata:
  name: sm4depth
spec:
  template:
    spec:
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: server
          env:
            # The CUDA driver's JIT cache under the writable /tmp (the root filesystem is not).
            - name: CUDA_CACHE_PATH
              value: /tmp/cuda-cache
          resources:
            requests:
              cpu: "2"
              memory: 6Gi
              nvidia.com/gpu: "1"
            limits:
              cpu: "4"
              memory: 12Gi
              nvidia.com/gpu: "1"
          # CUDA context creation and the warm-up batches on top of the model load.
          startupProbe:
            failureThreshold: 120
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
