# Workers: a Deployment, scaled by its replicas (`kubectl scale deployment/pbrl-worker
# --replicas=N`). Workers are stateless: a pod that goes away hands back, or loses after the
# coordinator's heartbeat timeout, the tasks it held, and they resume from their last checkpoint.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: pbrl-worker
  labels:
    app.kubernetes.io/name: pbrl
    app.kubernetes.io/component: worker
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: pbrl
      app.kubernetes.io/component: worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: pbrl
        app.kubernetes.io/component: worker
    spec:
      # SIGTERM is a warm stop: a worker whose tasks end within the grace period leaves cleanly;
      # one still training is killed at its end and its tasks are re-placed.
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 1000
        fsGroup: 1000
      containers:
        - name: worker
          image: pbrl
          # The flags name the environment below, so that `kubectl exec deploy/pbrl-worker --
          # pbrl jobs` reaches the coordinator with the same address and keys.
          args:
            - worker
            - join
            - --host
            - $(PBRL_HOST)
            - --server-key
            - $(PBRL_SERVER_KEY)
            - --client-key
            - $(PBRL_CLIENT_KEY)
            - --cache
            - /var/cache/pbrl
          env:
            - name: PBRL_HOST
              value: pbrl-coordinator:5555
            - name: PBRL_SERVER_KEY
              value: /etc/pbrl/keys/server.key
            - name: PBRL_CLIENT_KEY
              value: /etc/pbrl/keys/worker.key_secret
            # One task process per requested core. A worker sizes its torch threads by its CPU
            # affinity, which is the pod's own cores only under the kubelet's static CPU manager
            # policy (Guaranteed pods with whole cores, as here): see deploy/README.md.
            - name: PBRL_PROCS
              valueFrom:
                resourceFieldRef:
                  resource: requests.cpu
                  divisor: "1"
          resources:
            requests:
              cpu: "4"
              memory: 8Gi
            limits:
              cpu: "4"
              memory: 8Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: keys
              mountPath: /etc/pbrl/keys
              readOnly: true
            - name: cache
              mountPath: /var/cache/pbrl
            - name: tmp
              mountPath: /tmp
      volumes:
        # The coordinator's public key and this client's keypair; never the server's secret.
        - name: keys
          secret:
            secretName: pbrl-keys
            defaultMode: 0440
            items:
              - key: server.key
                path: server.key
              - key: worker.key_secret
                path: worker.key_secret
        # Checkpoint blobs fetched through the coordinator, by SHA-256: a cache, lost with the pod.
        - name: cache
          emptyDir: {}
        - name: tmp
          emptyDir: {}
