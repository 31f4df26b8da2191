"""Outside policies over the API: upload one (SB3 zip, ONNX), read what was stored.

`POST /api/v1/policies?format=sb3|onnx&env_id=Hopper-v5` takes the file as the raw
request body (`curl --data-binary @model.zip`). The file is loaded and checked in
memory first (worker/rl/outside_policy.py: an SB3 zip for its weights only, never
unpickled; ONNX, which holds no code); only then is it stored, content-addressed, by
server/policy_store.py. TorchScript runs code when loaded and is refused here (the
CLI takes it). A refused upload stores nothing. An evaluate job names the returned
id as `policy_id`. docs/interop.md.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Path, Query, Request, Response, status
from pydantic import BaseModel
from starlette.concurrency import run_in_threadpool

from server import policy_store
from server.api import API, Invalid, Message, errors
from server.deps import DataRootDep, SettingsDep, require_token

RESPONSES: dict[int | str, dict[str, Any]] = {
    404: {"model": Message, "description": "no policy of that id"},
    409: {"model": Message, "description": "the same file is stored for another env or format"},
    413: {"model": Message, "description": "the file is over the upload limit"},
    422: {"model": Invalid, "description": "bad format or env_id, or a malformed policy file"},
}

router = APIRouter(
    prefix=API, dependencies=[Depends(require_token)], responses=errors(400, 401, 503)
)


class PolicyPublic(BaseModel):
    id: str
    """The file's sha256: name it as an evaluate job's `policy_id`."""
    format: str
    env_id: str
    size: int
    sha256: str
    created_at: float
    info: dict[str, Any]
    """What the loader read: the SB3 policy's class, net_arch, activation, its observation
    normalization; the ONNX opset."""


class PoliciesPublic(BaseModel):
    items: list[PolicyPublic]


def _refuse(where: list[str], message: str) -> HTTPException:
    return HTTPException(422, detail=[{"loc": where, "msg": message, "type": "value_error"}])


def _check_query(fmt: str, env_id: str) -> None:
    from worker.rl.outside_policy import API_FORMATS, ENV_DIMS

    if fmt == "torchscript":
        raise _refuse(
            ["query", "format"],
            "torchscript runs code when loaded: not accepted over the API; export to ONNX, "
            "or evaluate it with `rolah evaluate --policy-format torchscript`",
        )
    if fmt not in API_FORMATS:
        raise _refuse(["query", "format"], f"{fmt!r} is not one of {list(API_FORMATS)}")
    if env_id not in ENV_DIMS:
        raise _refuse(["query", "env_id"], f"{env_id!r} is not one of {list(ENV_DIMS)}")


def _validated(data: bytes, fmt: str, env_id: str) -> dict[str, Any]:
    """The loader's description of the file; a 422 naming the problem when it does not load."""
    from worker.rl.outside_policy import PolicyError, load_policy

    try:
        policy = load_policy(data, fmt, env_id)
    except PolicyError as e:
        raise _refuse(["body"], str(e)) from e
    info = policy.describe()
    return {k: v for k, v in info.items() if k not in ("format", "sha256", "size", "env_id")}


@router.post(
    "/policies",
    status_code=status.HTTP_201_CREATED,
    response_model=PolicyPublic,
    tags=["policies"],
    responses={200: {"model": PolicyPublic, "description": "already stored"}, **RESPONSES},
)
async def upload_policy(
    request: Request,
    root: DataRootDep,
    settings: SettingsDep,
    response: Response,
    format: Annotated[str, Query(max_length=20, description="sb3 or onnx")],
    env_id: Annotated[str, Query(max_length=40, description="the task, e.g. Hopper-v5")],
) -> PolicyPublic:
    """Store a policy trained elsewhere, after loading it (the file is the raw body)."""
    from worker.rl.outside_policy import MAX_POLICY_BYTES

    _check_query(format, env_id)
    data = await request.body()  # the BodyLimit middleware bounds it (ROLAH_MAX_BODY_BYTES)
    limit = min(settings.max_body_bytes, MAX_POLICY_BYTES)
    if len(data) > limit:
        raise HTTPException(413, detail=f"policy file larger than {limit} bytes")
    if not data:
        raise _refuse(["body"], "empty body: send the policy file as the request body")
    info = await run_in_threadpool(_validated, data, format, env_id)
    try:
        meta, created = await run_in_threadpool(
            policy_store.store, root, data, format, env_id, info
        )
    except policy_store.PolicyConflict as e:
        raise HTTPException(409, detail=str(e)) from e
    if not created:
        response.status_code = status.HTTP_200_OK
    return PolicyPublic.model_validate(meta)


@router.get("/policies", response_model=PoliciesPublic, tags=["policies"])
def list_policies(root: DataRootDep) -> PoliciesPublic:
    """Every stored policy, newest first."""
    return PoliciesPublic(
        items=[PolicyPublic.model_validate(m) for m in policy_store.list_meta(root)]
    )


@router.get(
    "/policies/{policy_id}",
    response_model=PolicyPublic,
    tags=["policies"],
    responses={404: RESPONSES[404], 422: RESPONSES[422]},
)
def get_policy(
    root: DataRootDep,
    policy_id: Annotated[str, Path(pattern=policy_store.ID_PATTERN)],
) -> PolicyPublic:
    """A stored policy's record."""
    meta = policy_store.read_meta(root, policy_id)
    if meta is None:
        raise HTTPException(404, detail=f"no policy with id {policy_id}")
    return PolicyPublic.model_validate(meta)
