"""Two processes that find no experiment on a tracking server and both create it: the one that
loses the race (RESOURCE_ALREADY_EXISTS) takes the experiment the other made, as a sweep's jobs
in parallel processes (the default launcher) or on a cluster do."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
from mlflow.exceptions import RestException

from vlmplan import tracking

WANTED = {"vlmplan.a": "1"}


class RacedClient:
    """No experiment at the first look; made by someone else before this one's create."""

    def __init__(self, error_code: str = "RESOURCE_ALREADY_EXISTS") -> None:
        self.error_code, self.looks, self.tagged = error_code, 0, []

    def get_experiment_by_name(self, name):
        self.looks += 1
        return None if self.looks == 1 else SimpleNamespace(experiment_id="7", tags=dict(WANTED))

    def create_experiment(self, name, artifact_location=None, tags=None):
        raise RestException({"error_code": self.error_code, "message": f"{name} already exists"})

    def set_experiment_tag(self, experiment_id, key, value):
        self.tagged.append((key, value))


def test_the_loser_of_a_create_race_takes_the_experiment_the_winner_made():
    client = RacedClient()
    assert tracking._set_up_experiment(client, "http://127.0.0.1:5000", "vlmplan", WANTED) == "7"
    assert client.looks == 2


def test_any_other_create_error_is_raised():
    client = RacedClient("PERMISSION_DENIED")
    with pytest.raises(RestException):
        tracking._set_up_experiment(client, "http://127.0.0.1:5000", "vlmplan", WANTED)
