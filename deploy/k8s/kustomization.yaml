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
# The Deployment names the image `chorus`; this says where to pull it from. Without a registry
# host, `chorus:0.1.0` would mean Docker Hub's library/chorus, an image that is not ours. The
# default is a registry on the nodes' loopback (kind's and minikube's registry recipes use
# localhost:5000); point at yours in an overlay, or here:
#   kustomize edit set image chorus=registry.example/chorus:0.1.0
images:
  - name: chorus
    newName: localhost:5000/chorus
    newTag: 0.1.0
