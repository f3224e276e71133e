# kubectl apply -k deploy/k8s   (after creating the Secret `chorus-keys`: see deploy/README.md)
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
  - servicemonitor.yaml
# Point at your registry: `kustomize edit set image chorus=registry.example/chorus:0.1.0`.
images:
  - name: chorus
    newTag: 0.1.0
