# kubectl apply -f deploy/kubernetes/deployment.yaml -f deploy/kubernetes/service.yaml -f deploy/kubernetes/hpa.yaml
# after the Secrets lcd-secrets and lcd-tls exist (see secret.example.yaml and tls-secret.example.yaml; not
# `apply -f deploy/kubernetes/`, which would apply the examples' placeholders, and the InferenceService that needs KServe).
#
# TLS on REST and gRPC (LCD_TLS_CERT / LCD_TLS_KEY from the lcd-tls Secret, mounted read-only); the
# probes use the plain-HTTP health port (LCD_HEALTH_PORT: /healthz and /readyz only), which needs no
# certificate. Mutual TLS: add ca.crt to the Secret and uncomment LCD_TLS_CLIENT_CA below.
#
# `lcd serve` replicas on one shared PostgreSQL submap store (LCD_SUBMAP_STORE, from the
# Secret). The image is docker/Dockerfile's: build it, push it to your registry and put
# its name below. Every setting is an LCD_* variable (lcd.server.settings.Settings).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: lcd
  labels:
    app.kubernetes.io/name: lcd
    app.kubernetes.io/component: server
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: lcd
      app.kubernetes.io/component: server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0    # a new pod is ready (models loaded, warmed up) before an old one goes
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: lcd
        app.kubernetes.io/component: server
    spec:
      # > preStop sleep (5 s) + LCD_DRAIN_TIMEOUT_S (10 s): a stopped pod drains before SIGKILL
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001       # the image's `lcd` user
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: lcd
              app.kubernetes.io/component: server
      containers:
        - name: lcd
          image: lcd-service:latest    # REPLACE: <registry>/lcd-service:<tag>, built from docker/Dockerfile
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: health
              containerPort: 8080
              protocol: TCP
          env:
            - name: LCD_HOST
              value: "0.0.0.0"
            - name: LCD_TLS_CERT
              value: /etc/lcd/tls/tls.crt
            - name: LCD_TLS_KEY
              value: /etc/lcd/tls/tls.key
            # - name: LCD_TLS_CLIENT_CA       # mutual TLS: clients need a certificate this CA signed
            #   value: /etc/lcd/tls/ca.crt
            - name: LCD_HEALTH_PORT
              value: "8080"
            - name: LCD_SUBMAP_STORE
              valueFrom:
                secretKeyRef:
                  name: lcd-secrets
                  key: submap-store
            - name: LCD_API_KEYS
              valueFrom:
                secretKeyRef:
                  name: lcd-secrets
                  key: api-keys
            # the thread budget is the CPU limit (the pod sees every core of the node otherwise)
            - name: LCD_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: lcd
                  resource: limits.cpu
                  divisor: "1"
            - name: LCD_DRAIN_TIMEOUT_S
              value: "10"
            - name: LCD_LOG_LEVEL
              value: info
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 4Gi
          # ready = models loaded and warmed up; 503 while loading or draining
          startupProbe:
            httpGet:
              path: /readyz
              port: health
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 36     # 3 minutes to load and warm up
          readinessProbe:
            httpGet:
              path: /readyz
              port: health
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: health
            periodSeconds: 10
            timeoutSeconds: 2
            failureThreshold: 3
          lifecycle:
            preStop:
              # let the endpoints controller take the pod out of the Service before the drain starts
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data       # the local data folder (LCD_DATA_DIR); submaps live in PostgreSQL
              mountPath: /app/lcd-data
            - name: tmp
              mountPath: /tmp
            - name: tls        # the server certificate and key (and ca.crt for mutual TLS)
              mountPath: /etc/lcd/tls
              readOnly: true
      volumes:
        - name: data
          emptyDir: {}
        - name: tmp
          emptyDir: {}
        - name: tls
          secret:
            secretName: lcd-tls
            defaultMode: 0440
