"""A stock gRPC client: calls a psqd method knowing nothing but the address.

    grpc_reflection_client.py ADDR [SERVICE/METHOD [REQUEST_JSON]]

The method defaults to psqd.v1.Coordinator/GetStatus and the request to {}; e.g.
`grpc_reflection_client.py 127.0.0.1:50053 psqd.v1.Policy/Act '{"observation": [-9, -9]}'`.
It discovers the service through server reflection, builds the message classes from the
served descriptors, calls the method with the request (protobuf's JSON form) and prints the
reply as JSON. Used by the end-to-end tests to show that off-the-shelf clients work. Exit code 3:
grpcio is not installed.
"""

import sys

try:
    import grpc
    from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory
    from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
except ImportError as e:  # pragma: no cover - depends on the machine
    print(f"grpcio/grpcio-reflection not installed: {e}", file=sys.stderr)
    sys.exit(3)


def main(addr: str, target: str = "psqd.v1.Coordinator/GetStatus", request: str = "{}") -> None:
    service, _, method_name = target.rpartition("/")
    channel = grpc.insecure_channel(addr)
    stub = reflection_pb2_grpc.ServerReflectionStub(channel)

    def ask(**kw):
        return next(iter(stub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(**kw)]), timeout=10)))

    services = [s.name for s in ask(list_services="").list_services_response.service]
    if service not in services:
        raise SystemExit(f"{service} not listed by reflection: {services}")
    # The file defining the service, then every file it imports, as reflection serves them.
    protos = {}
    todo = [("symbol", service)]
    while todo:
        kind, name = todo.pop()
        reply = ask(file_containing_symbol=name) if kind == "symbol" else ask(file_by_filename=name)
        for raw in reply.file_descriptor_response.file_descriptor_proto:
            fd = descriptor_pb2.FileDescriptorProto.FromString(raw)
            if fd.name not in protos:
                protos[fd.name] = fd
                todo.extend(("file", dep) for dep in fd.dependency if dep not in protos)
    pool = descriptor_pool.DescriptorPool()
    added = set()

    def add(name):
        if name in added:
            return
        for dep in protos[name].dependency:
            add(dep)
        pool.Add(protos[name])
        added.add(name)

    for name in protos:
        add(name)
    method = pool.FindServiceByName(service).methods_by_name.get(method_name)
    if method is None:
        raise SystemExit(f"{service} has no method {method_name}")
    request_cls = message_factory.GetMessageClass(method.input_type)
    reply_cls = message_factory.GetMessageClass(method.output_type)
    call = channel.unary_unary(
        f"/{service}/{method_name}",
        request_serializer=request_cls.SerializeToString,
        response_deserializer=reply_cls.FromString,
    )
    message = json_format.Parse(request, request_cls())
    print(json_format.MessageToJson(call(message, timeout=10)))


if __name__ == "__main__":
    main(*sys.argv[1:4])
