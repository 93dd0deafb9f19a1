# adapt2reward on Kubernetes: `kubectl apply -k deploy/` (or `kubectl apply -f deploy/` without
# this file). The images are the ones docker/ builds (a2r-server, a2r-model); push them to your
# registry and set `images:` below, e.g. newName: registry.example.com/a2r-server.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: adapt2reward
resources:
  - configmap.yaml
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
images:
  - name: a2r-server
    newTag: latest
  - name: a2r-model
    newTag: latest
