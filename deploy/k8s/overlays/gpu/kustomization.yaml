# sm4depth on NVIDIA GPU nodes (the NVIDIA device plugin advertises nvidia.com/gpu):
#   kubectl apply -k deploy/k8s/overlays/gpu -n NAMESPACE
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
labels:
  - pairs:
      app.kubernetes.io/variant: gpu
    includeSelectors: false
    includeTemplates: true
images:
  - name: sm4depth
    newName: sm4depth
    newTag: cuda
patches:
  - target:
      kind: Deployment
      name: sm4depth
    patch: |-
      - op: add
        path: /spec/template/spec/containers/0/args/-
        value: --device
      - op: add
        path: /spec/template/spec/containers/0/args/-
        value: cuda
  - path: deployment-gpu.yaml
