# The fusion job against the DaskCluster of daskcluster.yaml: a scene already on the
# depfusion-stores volume (/data/templeRing, e.g. copied with `kubectl cp` into a pod that
# mounts it) is fused into /data/templeRing.zarr by the cluster's workers.
#
#   kubectl apply -f deploy/kubernetes/run-job.yaml
#   kubectl logs -f job/depfusion-run
apiVersion: batch/v1
kind: Job
metadata:
  name: depfusion-run
spec:
  backoffLimit: 0
  template:
    spec:
      restartPolicy: Never
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        fsGroup: 1000
      containers:
        - name: run
          image: "depfusion:0.1.0"
          imagePullPolicy: IfNotPresent
          args:
            - depfusion
            - run
            - /data/templeRing
            - --out
            - /data/templeRing.zarr
            - --overwrite
            - --scheduler
            - tcp://depfusion-scheduler:8786
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
          volumeMounts:
            - name: stores
              mountPath: /data
      volumes:
        - name: stores
          persistentVolumeClaim:
            claimName: depfusion-stores
