from fastapi import APIRouter, HTTPException, Response, status

from services.analysis.api import (
    LabelPublic,
    RemappingCreate,
    RemappingPublic,
    TableName,
    TableProblem,
    errors,
    png,
)
from services.analysis.deps import State, table_or_404
from services.analysis.store import BuiltinTableError
from services.core.labels import BUILTIN_TABLES, RemappingError, RemappingTable

router = APIRouter(prefix="/remappings", tags=["remappings"])


def public(table: RemappingTable) -> RemappingPublic:
    return RemappingPublic(
        name=table.name,
        builtin=table.name in BUILTIN_TABLES,
        mapping=table.as_dict(),
        targets=[
            LabelPublic(id=x.id, name=x.name, color=list(x.color)) for x in table.target_labels
        ],
    )


@router.get("", response_model=list[RemappingPublic])
def list_remappings(state: State) -> list[RemappingPublic]:
    """Every table: the built-in identity and paper (Table I), then the user's."""
    return [public(t) for t in state.store.tables()]


@router.get("/{name}", response_model=RemappingPublic, responses=errors(404, 422))
def read_remapping(name: TableName, state: State) -> RemappingPublic:
    """One table and its target label set."""
    return public(table_or_404(state, name))


@router.get(
    "/{name}/figure.png",
    response_class=Response,
    responses=png("Fig. 5 for this table") | errors(404, 422),
)
def remapping_picture(name: TableName, state: State) -> Response:
    """Fig. 5: RGB, the 13-label map and this table's remapped map for sample frames."""
    from services.studies.figures import remapping_figure

    table = table_or_404(state, name)
    return Response(remapping_figure(state.remapping_samples(), table), media_type="image/png")


@router.put(
    "/{name}",
    response_model=RemappingPublic,
    responses={201: {"model": RemappingPublic, "description": "Created"}}
    | errors(409, 422, e422=TableProblem),
)
def put_remapping(
    name: TableName, body: RemappingCreate, state: State, response: Response
) -> RemappingPublic:
    """Create or replace a table; 422 names the label that is missing or unknown."""
    try:
        table = RemappingTable.from_mapping(name, body.mapping)
        created = state.store.put_table(table)
    except RemappingError as err:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT, {"message": str(err), "label": err.label}
        ) from None
    except BuiltinTableError as err:
        raise HTTPException(status.HTTP_409_CONFLICT, str(err)) from None
    response.status_code = status.HTTP_201_CREATED if created else status.HTTP_200_OK
    return public(table)


@router.delete("/{name}", status_code=status.HTTP_204_NO_CONTENT, responses=errors(404, 409, 422))
def delete_remapping(name: TableName, state: State) -> Response:
    """Delete a user table; the built-in ones cannot be deleted (409)."""
    try:
        deleted = state.store.delete_table(name)
    except BuiltinTableError as err:
        raise HTTPException(status.HTTP_409_CONFLICT, str(err)) from None
    if not deleted:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no remapping table named {name!r}")
    return Response(status_code=status.HTTP_204_NO_CONTENT)
