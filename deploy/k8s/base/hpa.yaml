# Scales on frames in flight per pod (received and not yet answered: queued plus running), a
# Pods metric from the custom metrics API. prometheus-adapter serves it from Prometheus'
# scrape of /metrics: see ../prometheus-adapter/values.yaml.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: sm4depth
  labels:
    app.kubernetes.io/name: sm4depth
    app.kubernetes.io/component: server
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: sm4depth
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Pods
      pods:
        metric:
          name: sm4depth_frames_in_flight
        # Two batches' worth (max-batch-size 4) per pod on average: one running, one waiting.
        target:
          type: AverageValue
          averageValue: "8"
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    # A pod removed drains its streams (clients reopen them elsewhere): scale down slowly.
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
