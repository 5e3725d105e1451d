apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: sm4depth
  labels:
    app.kubernetes.io/name: sm4depth
    app.kubernetes.io/component: server
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: sm4depth
      app.kubernetes.io/component: server
