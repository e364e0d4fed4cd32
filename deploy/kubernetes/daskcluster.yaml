# depfusion on Kubernetes with the dask operator (dask-kubernetes, `kubernetes.dask.org/v1`).
#
#   helm install --repo https://helm.dask.org --create-namespace -n dask-operator \
#        --generate-name dask-kubernetes-operator        # once per Kubernetes cluster
#   kubectl apply -f deploy/kubernetes/daskcluster.yaml   # volume + scheduler + workers
#   kubectl scale daskworkergroup depfusion-default --replicas 8
#   kubectl apply -f deploy/kubernetes/run-job.yaml       # the fusion job
#   kubectl port-forward svc/depfusion-scheduler 8787     # dashboard on http://127.0.0.1:8787
#
# The image is deploy/Dockerfile, pushed where the cluster can pull it; edit `image:` below.
# Stores live on the PersistentVolumeClaim `depfusion-stores`, mounted at /data in every
# worker and in the job: it must be ReadWriteMany (NFS, CephFS, EFS, Filestore, ...).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: depfusion-stores
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 50Gi
  # storageClassName: nfs-client
---
apiVersion: kubernetes.dask.org/v1
kind: DaskCluster
metadata:
  name: depfusion
spec:
  worker:
    replicas: 4
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        fsGroup: 1000
      containers:
        - name: worker
          image: "depfusion:0.1.0"
          imagePullPolicy: IfNotPresent
          # The operator sets DASK_SCHEDULER_ADDRESS and DASK_WORKER_NAME.
          # One single-threaded worker per pod: PyMaxflow holds the GIL.
          args:
            - dask
            - worker
            - --name
            - $(DASK_WORKER_NAME)
            - --nthreads
            - "1"
            - --nworkers
            - "1"
            - --memory-limit
            - 4GiB
            - --dashboard
            - --dashboard-address
            - "8788"
          ports:
            - name: http-dashboard
              containerPort: 8788
              protocol: TCP
          resources:
            requests:
              cpu: "1"
              memory: 4Gi
            limits:
              cpu: "1"
              memory: 5Gi
          volumeMounts:
            - name: stores
              mountPath: /data
      volumes:
        - name: stores
          persistentVolumeClaim:
            claimName: depfusion-stores
  scheduler:
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
      containers:
        - name: scheduler
          image: "depfusion:0.1.0"
          imagePullPolicy: IfNotPresent
          args:
            - dask
            - scheduler
            - --port
            - "8786"
            - --dashboard-address
            - ":8787"
          ports:
            - name: tcp-comm
              containerPort: 8786
              protocol: TCP
            - name: http-dashboard
              containerPort: 8787
              protocol: TCP
          readinessProbe:
            httpGet:
              port: http-dashboard
              path: /health
            initialDelaySeconds: 5
            periodSeconds: 10
          livenessProbe:
            httpGet:
              port: http-dashboard
              path: /health
            initialDelaySeconds: 15
            periodSeconds: 20
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
    service:
      # Inside the Kubernetes cluster only; use `kubectl port-forward` for the dashboard.
      type: ClusterIP
      selector:
        dask.org/cluster-name: depfusion
        dask.org/component: scheduler
      ports:
        - name: tcp-comm
          protocol: TCP
          port: 8786
          targetPort: "tcp-comm"
        - name: http-dashboard
          protocol: TCP
          port: 8787
          targetPort: "http-dashboard"
