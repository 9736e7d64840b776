# prometheus-adapter configuration: publish the service's queue-depth gauge as the custom metric
# `scalablemap_queue_depth` of each pod (used by hpa.yaml).
apiVersion: v1
kind: ConfigMap
metadata:
  name: prometheus-adapter-scalablemap
data:
  config.yaml: |
    rules:
      - seriesQuery: 'scalablemap_queue_depth{namespace!="",pod!=""}'
        resources:
          overrides:
            namespace: {resource: namespace}
            pod: {resource: pod}
        name:
          matches: "^scalablemap_queue_depth$"
          as: "scalablemap_queue_depth"
        metricsQuery: 'max_over_time(scalablemap_queue_depth{<<.LabelMatchers>>}[1m])'
