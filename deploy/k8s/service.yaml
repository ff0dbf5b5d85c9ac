# One Service for both ports. gRPC is HTTP/2 on long-lived connections: put an L7 (HTTP/2
# aware) load balancer or a service mesh in front so calls, not connections, are balanced.
apiVersion: v1
kind: Service
metadata:
  name: raceline
  labels:
    app.kubernetes.io/name: raceline
spec:
  selector:
    app.kubernetes.io/name: raceline
  ports:
    - name: http
      port: 8080
      targetPort: http
      protocol: TCP
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
