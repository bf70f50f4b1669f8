"""A stock gRPC client: calls psqd.v1.Coordinator/GetStatus knowing nothing but the address.

It discovers the service through server reflection, builds the message classes from the
served descriptors, calls GetStatus and prints the reply as JSON. Used by the end-to-end
tests to show that off-the-shelf clients work. Exit code 3: grpcio is not installed.
"""

import sys

try:
    import grpc
    from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory
    from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
except ImportError as e:  # pragma: no cover - depends on the machine
    print(f"grpcio/grpcio-reflection not installed: {e}", file=sys.stderr)
    sys.exit(3)

SERVICE = "psqd.v1.Coordinator"


def main(addr: str) -> None:
    channel = grpc.insecure_channel(addr)
    stub = reflection_pb2_grpc.ServerReflectionStub(channel)

    def ask(**kw):
        return next(iter(stub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(**kw)]), timeout=10)))

    services = [s.name for s in ask(list_services="").list_services_response.service]
    if SERVICE not in services:
        raise SystemExit(f"{SERVICE} not listed by reflection: {services}")
    files = ask(file_containing_symbol=SERVICE).file_descriptor_response.file_descriptor_proto
    pool = descriptor_pool.DescriptorPool()
    pending = [descriptor_pb2.FileDescriptorProto.FromString(b) for b in files]
    # Add files once their dependencies are in the pool.
    while pending:
        progressed = False
        for fd in list(pending):
            try:
                pool.Add(fd)
                pending.remove(fd)
                progressed = True
            except TypeError:
                pass
        if not progressed:
            for fd in pending:
                pool.Add(fd)
            break
    method = pool.FindServiceByName(SERVICE).FindMethodByName("GetStatus")
    request_cls = message_factory.GetMessageClass(method.input_type)
    reply_cls = message_factory.GetMessageClass(method.output_type)
    call = channel.unary_unary(
        f"/{SERVICE}/GetStatus",
        request_serializer=request_cls.SerializeToString,
        response_deserializer=reply_cls.FromString,
    )
    print(json_format.MessageToJson(call(request_cls(), timeout=10)))


if __name__ == "__main__":
    main(sys.argv[1])
