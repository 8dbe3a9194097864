"""The maps a mapper holds, by id: made on first use with the settings for that map, read under a lock
(the mapper thread adds maps while api threads list and read them)."""

from __future__ import annotations

import logging
import threading

from schemas.models import UNCERTAIN_MODELS
from services.mapper.map_state import MapState
from services.mapper.settings import MapperSettings
from services.runtime.errors import NotFoundError

log = logging.getLogger("sonarmap.mapper")


class Maps:
    def __init__(self, settings: MapperSettings) -> None:
        self.settings = settings
        self._maps: dict[str, MapState] = {}
        self._lock = threading.Lock()

    def ids(self) -> list[str]:
        with self._lock:
            return sorted(self._maps)

    def all(self) -> dict[str, MapState]:
        """A copy of the id -> map table."""
        with self._lock:
            return dict(self._maps)

    def replace(self, maps: dict[str, MapState]) -> None:
        with self._lock:
            self._maps = dict(maps)

    def find(self, map_id: str) -> MapState | None:
        with self._lock:
            return self._maps.get(map_id)

    def get(self, map_id: str) -> MapState:
        """The map; NotFoundError if it does not exist."""
        state = self.find(map_id)
        if state is None:
            msg = f"map {map_id!r} does not exist"
            raise NotFoundError(msg)
        return state

    def for_map(self, map_id: str) -> MapState:
        """The map, made with the settings' model, fusion and weights for it if it does not exist yet."""
        with self._lock:
            state = self._maps.get(map_id)
            if state is None:
                model = self.settings.model_for(map_id)
                cfg = self.settings
                weights = {r: w for m, r, w in cfg.contribution_weights if m == map_id}
                state = self._maps[map_id] = MapState(
                    map_id, cfg.resolution_m, model, cfg.fusion_for(map_id), cfg.dynamic_for(map_id),
                    local_resolution_m=cfg.local_res_m, local_size_cells=cfg.local_size_cells,
                    anchor_policy=cfg.anchor_policy, weights=weights,
                )
                log.info("map %s created (%.3f m cells, %s model)", map_id, self.settings.resolution_m,
                         model, extra={"map_id": map_id})
                if model in UNCERTAIN_MODELS and cfg.fusion_for(map_id) != "independent":
                    log.warning("map %s: fusion %s applies to the halting and simplified models; the %s model takes "
                                "IR readings independently (--map-model %s=halting to fuse)", map_id,
                                cfg.fusion_for(map_id), model, map_id, extra={"map_id": map_id})
            return state
