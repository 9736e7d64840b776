# ScalableMap Serve on NVIDIA GPU nodes (one whole GPU per pod; batched forward on CUDA). Probes: startup and readiness on /readyz (loaded, warm, not draining),
# liveness on /healthz (cheap, never blocked by the model, never failed while draining).
# Termination budget: preStop 5 s + drain delay 2 s + drain timeout 30 s + margin 8 s = 45 s.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: scalablemap-cuda
  labels: {app.kubernetes.io/name: scalablemap, app.kubernetes.io/component: inference, variant: cuda}
spec:
  replicas: 2
  revisionHistoryLimit: 3
  selector:
    matchLabels: {app.kubernetes.io/name: scalablemap, variant: cuda}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxSurge: 1, maxUnavailable: 0}
  template:
    metadata:
      labels: {app.kubernetes.io/name: scalablemap, app.kubernetes.io/component: inference, variant: cuda}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 45
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 1000
        fsGroup: 1000
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: scalablemap
          image: scalablemap-serve:cuda
          imagePullPolicy: IfNotPresent
          ports:
            - {name: http, containerPort: 8000, protocol: TCP}
          env:
            - {name: SCALABLEMAP_HOST, value: "0.0.0.0"}
            - {name: SCALABLEMAP_PORT, value: "8000"}
            - {name: SCALABLEMAP_DEVICE, value: cuda}
            - {name: SCALABLEMAP_MAX_BATCH_SIZE, value: "8"}
            - {name: SCALABLEMAP_MAX_WAIT_MS, value: "5"}
            - {name: PYTORCH_CUDA_ALLOC_CONF, value: "expandable_segments:True"}
            - {name: SCALABLEMAP_MAX_QUEUE, value: "32"}
            - {name: SCALABLEMAP_TORCH_THREADS, value: "4"}
            - {name: OMP_NUM_THREADS, value: "4"}
            - {name: SCALABLEMAP_DRAIN_DELAY_S, value: "2"}
            - {name: SCALABLEMAP_DRAIN_TIMEOUT_S, value: "30"}
            - {name: SCALABLEMAP_LOG_JSON, value: "true"}
          resources:
            # Guaranteed QoS; the GPU goes in limits (requests, if given, must equal it)
            requests: {cpu: "4", memory: 8Gi, nvidia.com/gpu: 1}
            limits: {cpu: "4", memory: 8Gi, nvidia.com/gpu: 1}
          startupProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 2
            failureThreshold: 150  # 300 s for the worst-case load + warm-up
            timeoutSeconds: 2
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 2
            failureThreshold: 2
            timeoutSeconds: 2
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
            failureThreshold: 3
            timeoutSeconds: 2
          lifecycle:
            preStop:
              # endpoints are removed asynchronously: keep serving while kube-proxy / ingress catch up
              exec: {command: ["python", "-c", "import time; time.sleep(5)"]}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: tmp, mountPath: /tmp}
            - {name: dshm, mountPath: /dev/shm}
      volumes:
        - name: tmp
          emptyDir: {sizeLimit: 256Mi}
        - name: dshm
          emptyDir: {medium: Memory, sizeLimit: 1Gi}
      tolerations:
        - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
      affinity:
        nodeAffinity:
          requiredDuringSchedulingIgnoredDuringExecution:
            nodeSelectorTerms:
              - matchExpressions:
                  - {key: nvidia.com/gpu.present, operator: In, values: ["true"]}
