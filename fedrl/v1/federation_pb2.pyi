from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Mode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    MODE_UNSPECIFIED: _ClassVar[Mode]
    MODE_SYNCHRONOUS: _ClassVar[Mode]
    MODE_ASYNCHRONOUS: _ClassVar[Mode]

class UpdateKind(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    UPDATE_KIND_UNSPECIFIED: _ClassVar[UpdateKind]
    UPDATE_KIND_TRAINED: _ClassVar[UpdateKind]
    UPDATE_KIND_INITIAL: _ClassVar[UpdateKind]

class RoundState(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ROUND_STATE_UNSPECIFIED: _ClassVar[RoundState]
    ROUND_STATE_WAITING_FOR_MODEL: _ClassVar[RoundState]
    ROUND_STATE_OPEN: _ClassVar[RoundState]
    ROUND_STATE_COMPLETE: _ClassVar[RoundState]
MODE_UNSPECIFIED: Mode
MODE_SYNCHRONOUS: Mode
MODE_ASYNCHRONOUS: Mode
UPDATE_KIND_UNSPECIFIED: UpdateKind
UPDATE_KIND_TRAINED: UpdateKind
UPDATE_KIND_INITIAL: UpdateKind
ROUND_STATE_UNSPECIFIED: RoundState
ROUND_STATE_WAITING_FOR_MODEL: RoundState
ROUND_STATE_OPEN: RoundState
ROUND_STATE_COMPLETE: RoundState

class TensorSpec(_message.Message):
    __slots__ = ("name", "dtype", "shape")
    NAME_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    name: str
    dtype: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, name: _Optional[str] = ..., dtype: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ...) -> None: ...

class Payload(_message.Message):
    __slots__ = ("tensors", "total_bytes", "checksum", "checksum_algorithm")
    TENSORS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_BYTES_FIELD_NUMBER: _ClassVar[int]
    CHECKSUM_FIELD_NUMBER: _ClassVar[int]
    CHECKSUM_ALGORITHM_FIELD_NUMBER: _ClassVar[int]
    tensors: _containers.RepeatedCompositeFieldContainer[TensorSpec]
    total_bytes: int
    checksum: bytes
    checksum_algorithm: str
    def __init__(self, tensors: _Optional[_Iterable[_Union[TensorSpec, _Mapping]]] = ..., total_bytes: _Optional[int] = ..., checksum: _Optional[bytes] = ..., checksum_algorithm: _Optional[str] = ...) -> None: ...

class JoinRequest(_message.Message):
    __slots__ = ("client_id", "capabilities")
    class CapabilitiesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    CLIENT_ID_FIELD_NUMBER: _ClassVar[int]
    CAPABILITIES_FIELD_NUMBER: _ClassVar[int]
    client_id: str
    capabilities: _containers.ScalarMap[str, str]
    def __init__(self, client_id: _Optional[str] = ..., capabilities: _Optional[_Mapping[str, str]] = ...) -> None: ...

class RunConfig(_message.Message):
    __slots__ = ("strategy", "mode", "min_clients", "rounds", "round_deadline_seconds", "strategy_config", "max_upload_bytes", "chunk_bytes", "max_num_samples")
    class StrategyConfigEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    STRATEGY_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    MIN_CLIENTS_FIELD_NUMBER: _ClassVar[int]
    ROUNDS_FIELD_NUMBER: _ClassVar[int]
    ROUND_DEADLINE_SECONDS_FIELD_NUMBER: _ClassVar[int]
    STRATEGY_CONFIG_FIELD_NUMBER: _ClassVar[int]
    MAX_UPLOAD_BYTES_FIELD_NUMBER: _ClassVar[int]
    CHUNK_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_NUM_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    strategy: str
    mode: Mode
    min_clients: int
    rounds: int
    round_deadline_seconds: float
    strategy_config: _containers.ScalarMap[str, float]
    max_upload_bytes: int
    chunk_bytes: int
    max_num_samples: int
    def __init__(self, strategy: _Optional[str] = ..., mode: _Optional[_Union[Mode, str]] = ..., min_clients: _Optional[int] = ..., rounds: _Optional[int] = ..., round_deadline_seconds: _Optional[float] = ..., strategy_config: _Optional[_Mapping[str, float]] = ..., max_upload_bytes: _Optional[int] = ..., chunk_bytes: _Optional[int] = ..., max_num_samples: _Optional[int] = ...) -> None: ...

class JoinResponse(_message.Message):
    __slots__ = ("config", "global_version", "rejoined")
    CONFIG_FIELD_NUMBER: _ClassVar[int]
    GLOBAL_VERSION_FIELD_NUMBER: _ClassVar[int]
    REJOINED_FIELD_NUMBER: _ClassVar[int]
    config: RunConfig
    global_version: int
    rejoined: bool
    def __init__(self, config: _Optional[_Union[RunConfig, _Mapping]] = ..., global_version: _Optional[int] = ..., rejoined: _Optional[bool] = ...) -> None: ...

class DownloadRequest(_message.Message):
    __slots__ = ("client_id", "after_version", "wait_seconds", "only_if_selected")
    CLIENT_ID_FIELD_NUMBER: _ClassVar[int]
    AFTER_VERSION_FIELD_NUMBER: _ClassVar[int]
    WAIT_SECONDS_FIELD_NUMBER: _ClassVar[int]
    ONLY_IF_SELECTED_FIELD_NUMBER: _ClassVar[int]
    client_id: str
    after_version: int
    wait_seconds: float
    only_if_selected: bool
    def __init__(self, client_id: _Optional[str] = ..., after_version: _Optional[int] = ..., wait_seconds: _Optional[float] = ..., only_if_selected: _Optional[bool] = ...) -> None: ...

class ModelHeader(_message.Message):
    __slots__ = ("version", "round", "payload", "run_complete")
    VERSION_FIELD_NUMBER: _ClassVar[int]
    ROUND_FIELD_NUMBER: _ClassVar[int]
    PAYLOAD_FIELD_NUMBER: _ClassVar[int]
    RUN_COMPLETE_FIELD_NUMBER: _ClassVar[int]
    version: int
    round: int
    payload: Payload
    run_complete: bool
    def __init__(self, version: _Optional[int] = ..., round: _Optional[int] = ..., payload: _Optional[_Union[Payload, _Mapping]] = ..., run_complete: _Optional[bool] = ...) -> None: ...

class NotModified(_message.Message):
    __slots__ = ("current_version", "run_complete", "not_selected")
    CURRENT_VERSION_FIELD_NUMBER: _ClassVar[int]
    RUN_COMPLETE_FIELD_NUMBER: _ClassVar[int]
    NOT_SELECTED_FIELD_NUMBER: _ClassVar[int]
    current_version: int
    run_complete: bool
    not_selected: bool
    def __init__(self, current_version: _Optional[int] = ..., run_complete: _Optional[bool] = ..., not_selected: _Optional[bool] = ...) -> None: ...

class ModelChunk(_message.Message):
    __slots__ = ("header", "data", "not_modified", "uploaded")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    NOT_MODIFIED_FIELD_NUMBER: _ClassVar[int]
    UPLOADED_FIELD_NUMBER: _ClassVar[int]
    header: ModelHeader
    data: bytes
    not_modified: NotModified
    uploaded: UploadResponse
    def __init__(self, header: _Optional[_Union[ModelHeader, _Mapping]] = ..., data: _Optional[bytes] = ..., not_modified: _Optional[_Union[NotModified, _Mapping]] = ..., uploaded: _Optional[_Union[UploadResponse, _Mapping]] = ...) -> None: ...

class UpdateHeader(_message.Message):
    __slots__ = ("client_id", "update_id", "kind", "base_version", "num_samples", "metrics", "payload", "next")
    class MetricsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    CLIENT_ID_FIELD_NUMBER: _ClassVar[int]
    UPDATE_ID_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    BASE_VERSION_FIELD_NUMBER: _ClassVar[int]
    NUM_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    METRICS_FIELD_NUMBER: _ClassVar[int]
    PAYLOAD_FIELD_NUMBER: _ClassVar[int]
    NEXT_FIELD_NUMBER: _ClassVar[int]
    client_id: str
    update_id: str
    kind: UpdateKind
    base_version: int
    num_samples: int
    metrics: _containers.ScalarMap[str, float]
    payload: Payload
    next: DownloadRequest
    def __init__(self, client_id: _Optional[str] = ..., update_id: _Optional[str] = ..., kind: _Optional[_Union[UpdateKind, str]] = ..., base_version: _Optional[int] = ..., num_samples: _Optional[int] = ..., metrics: _Optional[_Mapping[str, float]] = ..., payload: _Optional[_Union[Payload, _Mapping]] = ..., next: _Optional[_Union[DownloadRequest, _Mapping]] = ...) -> None: ...

class UpdateChunk(_message.Message):
    __slots__ = ("header", "data")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    header: UpdateHeader
    data: bytes
    def __init__(self, header: _Optional[_Union[UpdateHeader, _Mapping]] = ..., data: _Optional[bytes] = ...) -> None: ...

class UpdateChunks(_message.Message):
    __slots__ = ("chunks",)
    CHUNKS_FIELD_NUMBER: _ClassVar[int]
    chunks: _containers.RepeatedCompositeFieldContainer[UpdateChunk]
    def __init__(self, chunks: _Optional[_Iterable[_Union[UpdateChunk, _Mapping]]] = ...) -> None: ...

class ModelChunks(_message.Message):
    __slots__ = ("chunks",)
    CHUNKS_FIELD_NUMBER: _ClassVar[int]
    chunks: _containers.RepeatedCompositeFieldContainer[ModelChunk]
    def __init__(self, chunks: _Optional[_Iterable[_Union[ModelChunk, _Mapping]]] = ...) -> None: ...

class UploadResponse(_message.Message):
    __slots__ = ("round", "global_version", "duplicate", "message")
    ROUND_FIELD_NUMBER: _ClassVar[int]
    GLOBAL_VERSION_FIELD_NUMBER: _ClassVar[int]
    DUPLICATE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    round: int
    global_version: int
    duplicate: bool
    message: str
    def __init__(self, round: _Optional[int] = ..., global_version: _Optional[int] = ..., duplicate: _Optional[bool] = ..., message: _Optional[str] = ...) -> None: ...

class StatusRequest(_message.Message):
    __slots__ = ("client_id",)
    CLIENT_ID_FIELD_NUMBER: _ClassVar[int]
    client_id: str
    def __init__(self, client_id: _Optional[str] = ...) -> None: ...

class StatusResponse(_message.Message):
    __slots__ = ("global_version", "round", "state", "registered_clients", "pending_updates", "seconds_to_deadline", "rounds_total", "missed_rounds", "reported_this_round", "registered", "not_selected", "cohort_size")
    GLOBAL_VERSION_FIELD_NUMBER: _ClassVar[int]
    ROUND_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    REGISTERED_CLIENTS_FIELD_NUMBER: _ClassVar[int]
    PENDING_UPDATES_FIELD_NUMBER: _ClassVar[int]
    SECONDS_TO_DEADLINE_FIELD_NUMBER: _ClassVar[int]
    ROUNDS_TOTAL_FIELD_NUMBER: _ClassVar[int]
    MISSED_ROUNDS_FIELD_NUMBER: _ClassVar[int]
    REPORTED_THIS_ROUND_FIELD_NUMBER: _ClassVar[int]
    REGISTERED_FIELD_NUMBER: _ClassVar[int]
    NOT_SELECTED_FIELD_NUMBER: _ClassVar[int]
    COHORT_SIZE_FIELD_NUMBER: _ClassVar[int]
    global_version: int
    round: int
    state: RoundState
    registered_clients: int
    pending_updates: int
    seconds_to_deadline: float
    rounds_total: int
    missed_rounds: _containers.RepeatedScalarFieldContainer[int]
    reported_this_round: bool
    registered: bool
    not_selected: bool
    cohort_size: int
    def __init__(self, global_version: _Optional[int] = ..., round: _Optional[int] = ..., state: _Optional[_Union[RoundState, str]] = ..., registered_clients: _Optional[int] = ..., pending_updates: _Optional[int] = ..., seconds_to_deadline: _Optional[float] = ..., rounds_total: _Optional[int] = ..., missed_rounds: _Optional[_Iterable[int]] = ..., reported_this_round: _Optional[bool] = ..., registered: _Optional[bool] = ..., not_selected: _Optional[bool] = ..., cohort_size: _Optional[int] = ...) -> None: ...

class LeaveRequest(_message.Message):
    __slots__ = ("client_id", "reason")
    CLIENT_ID_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    client_id: str
    reason: str
    def __init__(self, client_id: _Optional[str] = ..., reason: _Optional[str] = ...) -> None: ...

class LeaveResponse(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...
