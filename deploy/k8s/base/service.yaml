# One virtual IP: kube-proxy balances connections, not streams. A gRPC channel keeps one HTTP/2
# connection, so every stream of a client goes to the pod it first reached; fine for a few
# clients, for many long-lived streams use sm4depth-headless (client-side round_robin).
apiVersion: v1
kind: Service
metadata:
  name: sm4depth
  labels:
    app.kubernetes.io/name: sm4depth
    app.kubernetes.io/component: server
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: sm4depth
    app.kubernetes.io/component: server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
    - name: metrics
      port: 9090
      targetPort: metrics
      protocol: TCP
      appProtocol: http
