# One stable address in front of all replicas; kube-proxy spreads connections across ready pods.
apiVersion: v1
kind: Service
metadata:
  name: chorus
  labels:
    app.kubernetes.io/name: chorus
    app.kubernetes.io/component: server
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: chorus
    app.kubernetes.io/component: server
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP
