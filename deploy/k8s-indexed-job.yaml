# The simulate and render stages of pipelines/quick.yaml as 8 shards on Kubernetes: an Indexed
# Job runs `fovea run --shard K/8` in each pod (K = the pod's completion index), all writing to
# one ReadWriteMany volume; a second Job merges them and runs the rest of the pipeline.
# See docs/scale-out.md. Apply the shards, wait, then apply the merge:
#   kubectl apply -f deploy/k8s-indexed-job.yaml
#   kubectl wait --for=condition=complete job/fovea-quick-shards --timeout=24h
#   kubectl apply -f deploy/k8s-merge-job.yaml
apiVersion: batch/v1
kind: Job
metadata:
  name: fovea-quick-shards
spec:
  completionMode: Indexed
  completions: 8          # N: must match the /8 below
  parallelism: 8
  backoffLimit: 16        # a pod that dies is simply run again: its shard resumes
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: fovea
          image: fovea:latest   # an image with the fovea binary, built from this repository
          workingDir: /data
          command: ["sh", "-c"]
          args:
            - >-
              fovea --quiet run pipelines/quick.yaml --out /data
              --shard "${JOB_COMPLETION_INDEX}/8"
              -S threads=2
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {cpu: "2", memory: 4Gi}
          volumeMounts:
            - {name: data, mountPath: /data}
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: fovea-data   # ReadWriteMany; holds pipelines/ and receives datasets/
