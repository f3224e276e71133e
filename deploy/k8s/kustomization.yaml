# kubectl apply -k deploy/k8s   (the Secret `chorus-keys` is optional: see deploy/README.md)
# Needs no CRDs; add components/monitoring (Prometheus Operator) and components/models-volume
# from an overlay.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: chorus
labels:
  - pairs:
      app.kubernetes.io/part-of: chorus
resources:
  - namespace.yaml
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
# The Deployment names the image `chorus`; this sets only its tag, so that an overlay's
#   images: [{name: chorus, newName: registry.example/chorus, newTag: 0.1.0}]
# (or `kustomize edit set image chorus=registry.example/chorus:0.1.0` in the overlay) still finds
# the name `chorus` and points it at your registry. Renaming it here would hide it from every
# overlay. Unqualified, `chorus:0.1.0` is what `docker build -t chorus:0.1.0 .` tags and what
# `kind load docker-image chorus:0.1.0` / `minikube image load chorus:0.1.0` put on the nodes
# (imagePullPolicy IfNotPresent); on any other cluster set your registry in an overlay.
images:
  - name: chorus
    newTag: 0.1.0
