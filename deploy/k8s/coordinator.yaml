# The coordinator: one pod (a StatefulSet of one, so that its volume follows it) and the Service
# that workers and `pbrl` reach it by. Its SQLite database and checkpoint store are on the claim
# `state`; its CURVE keys come from the Secret `pbrl-keys` (make-secret.sh writes it).
apiVersion: v1
kind: Service
metadata:
  name: pbrl-coordinator
  labels:
    app.kubernetes.io/name: pbrl
    app.kubernetes.io/component: coordinator
spec:
  # A cluster IP rather than a headless service: the address stays the same when the pod is
  # rescheduled, so workers reconnect to it without resolving the name again.
  selector:
    app.kubernetes.io/name: pbrl
    app.kubernetes.io/component: coordinator
  ports:
    - name: zmq
      port: 5555
      targetPort: zmq
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: pbrl-coordinator
  labels:
    app.kubernetes.io/name: pbrl
    app.kubernetes.io/component: coordinator
spec:
  # Exactly one: the coordinator is the only writer of its database and store.
  replicas: 1
  serviceName: pbrl-coordinator
  selector:
    matchLabels:
      app.kubernetes.io/name: pbrl
      app.kubernetes.io/component: coordinator
  template:
    metadata:
      labels:
        app.kubernetes.io/name: pbrl
        app.kubernetes.io/component: coordinator
    spec:
      # Stopping finishes the request in hand; all state is already on the volume.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 1000
        fsGroup: 1000
      containers:
        - name: coordinator
          image: pbrl
          args:
            - coordinator
            - serve
            - --db
            - sqlite:////var/lib/pbrl/pbrl.db
            - --store
            - /var/lib/pbrl/store
            - --bind
            - tcp://0.0.0.0:5555
            - --keys
            - /etc/pbrl/keys
          ports:
            - name: zmq
              containerPort: 5555
          # Ready once bound. A probe's bare TCP connection ends mid-handshake, which the
          # coordinator logs at DEBUG only.
          readinessProbe:
            tcpSocket:
              port: zmq
            periodSeconds: 5
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: state
              mountPath: /var/lib/pbrl
            - name: keys
              mountPath: /etc/pbrl/keys
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        # Laid out as `coordinator serve --keys` reads it: the server's keypair and authorized/,
        # the public keys it lets in. Another client: its public key in the Secret and an item
        # here. The kubelet projects a changed Secret within a minute or so, and the coordinator
        # reads authorized/ at every new connection, so it needs no restart.
        - name: keys
          secret:
            secretName: pbrl-keys
            defaultMode: 0440
            items:
              - key: server.key
                path: server.key
              - key: server.key_secret
                path: server.key_secret
              - key: worker.key
                path: authorized/worker.key
        - name: tmp
          emptyDir: {}
  volumeClaimTemplates:
    - metadata:
        name: state
      spec:
        # Block storage (ReadWriteOnce): SQLite's WAL mode needs a local filesystem, not NFS.
        accessModes: [ReadWriteOnce]
        resources:
          requests:
            storage: 20Gi
