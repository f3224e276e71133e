# Node drains and cluster upgrades may evict only one replica at a time.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: chorus
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: chorus
      app.kubernetes.io/component: server
