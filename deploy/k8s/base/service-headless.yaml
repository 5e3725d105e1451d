# No virtual IP: the DNS name sm4depth-headless.<namespace>.svc resolves to every ready pod, and
# the client library (targets "dns:///sm4depth-headless.<namespace>.svc.cluster.local:50051")
# spreads streams over them with gRPC round_robin and client-side health checking. Pods that
# are not ready (loading, or terminating) are left out of the answer.
apiVersion: v1
kind: Service
metadata:
  name: sm4depth-headless
  labels:
    app.kubernetes.io/name: sm4depth
    app.kubernetes.io/component: server
spec:
  clusterIP: None
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: sm4depth
    app.kubernetes.io/component: server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
