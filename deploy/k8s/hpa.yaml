# Inference is CPU-bound and stateless: add replicas when the pods' CPU use passes 70% of requests.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: chorus
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: chorus
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    # Scale down slowly so a short lull does not drop capacity that the next burst needs.
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
