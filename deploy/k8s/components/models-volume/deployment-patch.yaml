# Strategic-merge patch on deployment.yaml: mount the claim read-only at /models and point the
# server's model repository there.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: chorus
spec:
  template:
    spec:
      containers:
        - name: chorus
          env:
            - name: CHORUS_MODEL_DIR
              value: /models
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
      volumes:
        - name: models
          persistentVolumeClaim:
            claimName: chorus-models
            readOnly: true
