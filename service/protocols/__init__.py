"""One codec per wire protocol: `v1` (Chorus JSON) and `v2` (Open Inference Protocol REST).

Each module holds its protocol's pydantic body models (the OpenAPI document and, where measured
as fast, the validation), the parsing of a body into a :class:`service.payloads.InferenceCall`
and the rendering of a :class:`service.runtime.Prediction` into response bytes. They know no
HTTP framework: the routers (`service.routers`) hand them bytes and header values.
"""
