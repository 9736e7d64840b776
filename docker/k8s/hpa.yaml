# Scale on the per-pod batcher queue depth (Prometheus metric `scalablemap_queue_depth`, a gauge), exposed to
# the HPA as a Pods metric by prometheus-adapter (rule in prometheus-adapter-rules.yaml). CPU alone is a poor
# signal for an inference server: a full queue with busy cores and an idle one look alike.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: scalablemap-cpu
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: scalablemap-cpu}
  minReplicas: 2
  maxReplicas: 20
  metrics:
    - type: Pods
      pods:
        metric: {name: scalablemap_queue_depth}
        target: {type: AverageValue, averageValue: "4"}
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies: [{type: Pods, value: 4, periodSeconds: 30}]
    scaleDown:
      stabilizationWindowSeconds: 300
      policies: [{type: Percent, value: 25, periodSeconds: 60}]
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: scalablemap-cuda
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: scalablemap-cuda}
  minReplicas: 1
  maxReplicas: 8
  metrics:
    - type: Pods
      pods:
        metric: {name: scalablemap_queue_depth}
        target: {type: AverageValue, averageValue: "8"}
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 600
