# Base for the sm4depth server; deploy an overlay (overlays/cpu or overlays/gpu), not this.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - deployment.yaml
  - service.yaml
  - service-headless.yaml
  - hpa.yaml
  - pdb.yaml
  - pvc.yaml
# A generated name (sm4depth-config-<hash>): a changed server.toml rolls the Deployment.
configMapGenerator:
  - name: sm4depth-config
    files:
      - server.toml
    options:
      labels:
        app.kubernetes.io/name: sm4depth
images:
  - name: sm4depth
    newName: sm4depth
    newTag: latest
