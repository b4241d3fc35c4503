# After every shard of deploy/k8s-indexed-job.yaml has completed: check and merge the shards,
# record them in pipelines/quick.lock.yaml on the shared volume, then run the remaining stages
# (train, ...) on the whole dataset. See docs/scale-out.md.
apiVersion: batch/v1
kind: Job
metadata:
  name: fovea-quick-merge
spec:
  backoffLimit: 2
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: fovea
          image: fovea:latest
          workingDir: /data
          command: ["sh", "-c"]
          args:
            - >-
              fovea merge pipelines/quick.yaml --out /data --shards 8 &&
              fovea --quiet run pipelines/quick.yaml --out /data -S threads=8
          resources:
            requests: {cpu: "8", memory: 8Gi}
          volumeMounts:
            - {name: data, mountPath: /data}
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: fovea-data
