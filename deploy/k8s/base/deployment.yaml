apiVersion: apps/v1
kind: Deployment
metadata:
  name: sm4depth
  labels:
    app.kubernetes.io/name: sm4depth
    app.kubernetes.io/component: server
spec:
  # No replicas: the HorizontalPodAutoscaler owns the count (minReplicas 2); a replicas field
  # here would reset it at every `kubectl apply`.
  revisionHistoryLimit: 5
  # Image pull + model load (startupProbe allows 300 s) + margin.
  progressDeadlineSeconds: 900
  minReadySeconds: 5
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  selector:
    matchLabels:
      app.kubernetes.io/name: sm4depth
      app.kubernetes.io/component: server
  template:
    metadata:
      labels:
        app.kubernetes.io/name: sm4depth
        app.kubernetes.io/component: server
      annotations:
        # The "kubernetes-pods" job of the usual Prometheus setups; the port is the metrics
        # containerPort and metrics-listen's port in server.toml.
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: /metrics
    spec:
      # Drain: preStop sleep 5 s (endpoints and DNS drop the pod first), then SIGTERM:
      # --shutdown-grace-ms 30000 for frames in flight, 2 s to close gRPC, 3 s margin.
      terminationGracePeriodSeconds: 40
      automountServiceAccountToken: false
      # No SM4DEPTH_* service-link variables (the server reads SM4DEPTH_LISTEN and
      # SM4DEPTH_METRICS_LISTEN; a Service named sm4depth would add SM4DEPTH_PORT and kin).
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: sm4depth
              app.kubernetes.io/component: server
      containers:
        - name: server
          image: sm4depth
          imagePullPolicy: IfNotPresent
          # Replaces the image's CMD (--checkpoint /models/best_ckpt); the overlays add --device.
          args:
            - --config
            - /etc/sm4depth/server.toml
            - --checkpoint
            - /models/best_ckpt
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9090
              protocol: TCP
          # grpc.health.v1 (kubelet's own gRPC probe). The server is NOT_SERVING while the model
          # loads and from SIGTERM on.
          startupProbe:
            grpc:
              port: 50051
              service: sm4depth.v1.DepthService
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50051
              service: sm4depth.v1.DepthService
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50051
              service: ""
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          lifecycle:
            preStop:
              exec:
                command: ["sleep", "5"]
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              cpu: "4"
              memory: 8Gi
          securityContext:
            runAsNonRoot: true
            runAsUser: 10001
            runAsGroup: 10001
            readOnlyRootFilesystem: true
            allowPrivilegeEscalation: false
            privileged: false
            capabilities:
              drop: ["ALL"]
            seccompProfile:
              type: RuntimeDefault
          volumeMounts:
            - name: config
              mountPath: /etc/sm4depth
              readOnly: true
            - name: models
              mountPath: /models
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: config
          configMap:
            name: sm4depth-config
        - name: models
          persistentVolumeClaim:
            claimName: sm4depth-models
            readOnly: true
        # The root filesystem is read-only; a small scratch /tmp for the libraries that want one.
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
