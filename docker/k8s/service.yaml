# One Service in front of both variants (selector on the app name); keep-alive friendly ClusterIP.
apiVersion: v1
kind: Service
metadata:
  name: scalablemap
  labels: {app.kubernetes.io/name: scalablemap}
spec:
  type: ClusterIP
  selector: {app.kubernetes.io/name: scalablemap}
  ports:
    - {name: http, port: 80, targetPort: http, protocol: TCP}
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: scalablemap
spec:
  maxUnavailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: scalablemap}
