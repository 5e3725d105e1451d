# Values for the prometheus-adapter Helm chart (prometheus-community/prometheus-adapter): serves
# sm4depth_frames_in_flight, a gauge the server exports on /metrics, as a Pods metric of the
# custom metrics API (custom.metrics.k8s.io/v1beta1) for the HorizontalPodAutoscaler in
# ../base/hpa.yaml. Prometheus must scrape the pods with their namespace and pod labels, as the
# usual "kubernetes-pods" job does from the prometheus.io/* annotations on the pod template.
#   helm install prometheus-adapter prometheus-community/prometheus-adapter \
#     -n monitoring -f deploy/k8s/prometheus-adapter/values.yaml \
#     --set prometheus.url=http://prometheus-server.monitoring.svc
#   kubectl get --raw \
#     "/apis/custom.metrics.k8s.io/v1beta1/namespaces/NAMESPACE/pods/*/sm4depth_frames_in_flight"
rules:
  default: false
  custom:
    - seriesQuery: 'sm4depth_frames_in_flight{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace:
            resource: namespace
          pod:
            resource: pod
      name:
        matches: "^sm4depth_frames_in_flight$"
        as: "sm4depth_frames_in_flight"
      # Averaged over a minute: a gauge sampled every scrape is spiky at batch boundaries.
      metricsQuery: 'avg(avg_over_time(<<.Series>>{<<.LabelMatchers>>}[1m])) by (<<.GroupBy>>)'
