# Stateless inference replicas: every pod loads the same bundles at start and answers any request,
# so the Service may send each request anywhere and the HPA may add or remove pods freely.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: chorus
spec:
  # No `replicas`: the HorizontalPodAutoscaler (hpa.yaml) owns the scale, and a `replicas` here
  # would reset it to that number on every `kubectl apply`. A new Deployment starts at 1 and the
  # HPA raises it to its minReplicas (2) within one sync period.
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: chorus
      app.kubernetes.io/component: server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # Start the new pod (and wait for /readyz) before taking an old one away.
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: chorus
        app.kubernetes.io/component: server
    spec:
      automountServiceAccountToken: false
      # Uvicorn finishes in-flight requests on SIGTERM; a forward pass takes milliseconds.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      # One replica per node where possible, so losing a machine loses at most one replica.
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: chorus
              app.kubernetes.io/component: server
      containers:
        - name: chorus
          image: chorus  # the tag: `images` in kustomization.yaml; the registry: an overlay's `images`
          imagePullPolicy: IfNotPresent
          # The image's CMD (`chorus serve --host 0.0.0.0 --port 8000`) is the one process here.
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
          env:
            # Models: the image's embedded repository by default; the models-volume component
            # (components/models-volume/) mounts a volume and sets CHORUS_MODEL_DIR instead.
            # Keys come from the Secret `chorus-keys` (see deploy/README.md); comma-separated.
            # Optional: without the Secret inference is open and reloads are refused.
            - name: CHORUS_API_KEYS
              valueFrom:
                secretKeyRef:
                  name: chorus-keys
                  key: api-keys
                  optional: true
            - name: CHORUS_ADMIN_KEYS
              valueFrom:
                secretKeyRef:
                  name: chorus-keys
                  key: admin-keys
                  optional: true
            # One onnxruntime intra-op thread per CPU of the limit below: the runtime would
            # otherwise size its pool from the node's cores and replicas would fight over them.
            - name: CHORUS_INFERENCE_THREADS
              value: "1"
          # Stop taking new connections only after the endpoint has left every Service: kube-proxy
          # and load balancers learn of the pod's termination a few seconds late, and connections
          # they still send must be served. Then uvicorn drains in-flight requests on SIGTERM.
          lifecycle:
            preStop:
              exec:
                command: ["python", "-c", "import time; time.sleep(5)"]
          # Memory from `benchmarks/serve.py --parts memory` (deploy/README.md, "Memory"): one
          # worker serving the embedded bundles peaked at 222 MiB under rounds of the largest
          # allowed requests (4096 rows, members: true) from 1 connection, 240 MiB from 8 and
          # 267 MiB from 32; the request is the last with a fifth more, the limit about twice it
          # (room for a reload's second copy of a bundle and for more concurrent bodies).
          resources:
            requests:
              cpu: 250m
              memory: 320Mi
            limits:
              cpu: "1"
              memory: 512Mi
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 30
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 2
            failureThreshold: 3
          # Ready only once every configured bundle is loaded and checked.
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            # The only writable path: Python's tempfile and ONNX Runtime may need scratch space.
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
