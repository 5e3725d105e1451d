# sm4depth on CPU nodes: kubectl apply -k deploy/k8s/overlays/cpu -n NAMESPACE
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
labels:
  - pairs:
      app.kubernetes.io/variant: cpu
    includeSelectors: false
    includeTemplates: true
images:
  - name: sm4depth
    newName: sm4depth
    newTag: latest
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
        value: cpu
