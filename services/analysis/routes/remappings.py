from fastapi import APIRouter, HTTPException, Request, Response, status

from services.analysis.api import LabelPublic, RemappingCreate, RemappingPublic
from services.analysis.store import BuiltinTableError, Store
from services.core.labels import BUILTIN_TABLES, RemappingError, RemappingTable

router = APIRouter(prefix="/remappings", tags=["remappings"])


def store_of(request: Request) -> Store:
    return request.app.state.store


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
def list_remappings(request: Request) -> list[RemappingPublic]:
    """Every table: the built-in identity and paper (Table I), then the user's."""
    return [public(t) for t in store_of(request).tables()]


@router.get("/{name}", response_model=RemappingPublic)
def read_remapping(name: str, request: Request) -> RemappingPublic:
    """One table and its target label set."""
    table = store_of(request).table(name)
    if table is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no remapping table named {name!r}")
    return public(table)


def sample_frames(request: Request) -> list:
    """A few frames of Town01 under ClearNoon, rendered once per service."""
    state = request.app.state
    if getattr(state, "samples", None) is None:
        from services.simulator.town import load_town
        from services.simulator.weather import WEATHERS
        from services.simulator.world import World

        world = World(load_town("Town01", 0), seed=0, vehicles=10, pedestrians=10)
        world.start_episode(WEATHERS[1], noisy=False)
        samples = []
        for tick in range(121):
            frame = world.observe(render=tick % 60 == 0)
            if frame is not None:
                samples.append((frame.rgb, frame.semantic))
            world.advance()
        state.samples = samples
    return state.samples


@router.get("/{name}/figure.png", response_class=Response)
def remapping_picture(name: str, request: Request) -> Response:
    """Fig. 5: RGB, the 13-label map and this table's remapped map for sample frames."""
    from services.analysis.figures import remapping_figure

    table = store_of(request).table(name)
    if table is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no remapping table named {name!r}")
    return Response(remapping_figure(sample_frames(request), table), media_type="image/png")


@router.put("/{name}", response_model=RemappingPublic)
def put_remapping(
    name: str, body: RemappingCreate, request: Request, response: Response
) -> RemappingPublic:
    """Create or replace a table; 422 names the label that is missing or unknown."""
    try:
        table = RemappingTable.from_mapping(name, body.mapping)
        created = store_of(request).put_table(table)
    except RemappingError as err:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT, {"message": str(err), "label": err.label}
        ) from None
    except BuiltinTableError as err:
        raise HTTPException(status.HTTP_409_CONFLICT, str(err)) from None
    response.status_code = status.HTTP_201_CREATED if created else status.HTTP_200_OK
    return public(table)


@router.delete("/{name}", status_code=status.HTTP_204_NO_CONTENT)
def delete_remapping(name: str, request: Request) -> Response:
    """Delete a user table; the built-in ones cannot be deleted (409)."""
    try:
        deleted = store_of(request).delete_table(name)
    except BuiltinTableError as err:
        raise HTTPException(status.HTTP_409_CONFLICT, str(err)) from None
    if not deleted:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no remapping table named {name!r}")
    return Response(status_code=status.HTTP_204_NO_CONTENT)
