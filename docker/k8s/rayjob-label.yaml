# Fleet labelling on KubeRay (ray.io/v1 RayJob): `scalablemap label --engine ray` on a cluster made for the job.
# See docs/fleet.md. The image is the project with the [ray] extra on top of Ray's own image of the pinned
# version (rayproject/ray:2.61.0-py311-gpu, then `pip install -c constraints.txt ".[ray]"`), tagged
# scalablemap-ray:2.61.0-gpu here.
# - Input: a manifest URI (s3://...), its image paths relative to its folder; the workers read them with
#   pyarrow's S3 file system (credentials from the pods' service account, e.g. IRSA on EKS).
# - Output: the driver (the entrypoint, run on the head pod) is the only writer: /labels, a volume that outlives
#   the cluster, so that a retried job (backoffLimit) resumes where the last one stopped, each sample once.
# - Model: one actor per GPU worker (num_gpus=1, batched forward); decode tasks on the workers' CPUs.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: scalablemap-label
  labels: {app.kubernetes.io/name: scalablemap, app.kubernetes.io/component: labelling}
spec:
  entrypoint: >-
    scalablemap label --engine ray
    --manifest s3://fleet-data/2026-12/manifest.jsonl
    --out /labels/2026-12
    --num-actors 4 --batch-size 16 --actor-cpus 2 --decode-cpus 1
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  backoffLimit: 2  # KubeRay >= 1.2: a failed run is retried on a new cluster; the rerun resumes from /labels
  activeDeadlineSeconds: 86400
  rayClusterSpec:
    rayVersion: "2.61.0"
    headGroupSpec:
      rayStartParams:
        num-cpus: "0"  # the head runs the driver only: no tasks or actors scheduled there
      template:
        spec:
          containers:
            - name: ray-head
              image: scalablemap-ray:2.61.0-gpu
              resources:
                requests: {cpu: "2", memory: 8Gi}
                limits: {cpu: "2", memory: 8Gi}
              volumeMounts:
                - {name: labels, mountPath: /labels}
          volumes:
            - name: labels
              persistentVolumeClaim: {claimName: scalablemap-labels}
    workerGroupSpecs:
      - groupName: gpu
        replicas: 4
        minReplicas: 4
        maxReplicas: 4
        rayStartParams: {}
        template:
          spec:
            containers:
              - name: ray-worker
                image: scalablemap-ray:2.61.0-gpu
                resources:  # one GPU: one model actor; the other CPUs decode (about 6 JPEGs per sample)
                  requests: {cpu: "8", memory: 32Gi, nvidia.com/gpu: "1"}
                  limits: {cpu: "8", memory: 32Gi, nvidia.com/gpu: "1"}
