# Optional: serve bundles from a volume instead of the image's embedded repository.
# Use it from an overlay:   resources: [<path>/deploy/k8s]   components: [<path>/deploy/k8s/components/models-volume]
# The claim is ReadOnlyMany so that replicas on different nodes mount the same bundles; a new
# bundle is published by writing it to the volume and calling POST /v1/models/{name}/reload.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
resources:
  - pvc.yaml
patches:
  - path: deployment-patch.yaml
# The claim must live where the pod does, whatever namespace the Deployment got (the base's
# `chorus`, or an overlay's): a component's own objects are not in the base, so the base's
# `namespace:` never reaches them.
replacements:
  - source:
      kind: Deployment
      name: chorus
      fieldPath: metadata.namespace
    targets:
      - select:
          kind: PersistentVolumeClaim
          name: chorus-models
        fieldPaths: [metadata.namespace]
        options:
          create: true
