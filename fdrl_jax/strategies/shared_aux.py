"""AM's auxiliary model as part of the federated model (docs/design.md §2.2, `--aux.share aggregate`).

The paper counts the auxiliary model in what each client uploads and downloads (its communication cost is
that of θ_baseline and θ̂, each at the sparsity of ST), so the wrapped strategy's payload gains an "aux"
network: averaged as the method averages its networks (its weights, mean or mean over holders), pruned by
ST like them, and adopted by every client with the global model. The wrapped strategy never sees it.
Strategies without a global model (FRD shares no weights) keep the auxiliary model local.
"""
from __future__ import annotations

from fdrl_jax.strategies.base import Strategy, average_network

AUX = "aux"


def _without_aux(payload: dict) -> dict:
    return {k: v for k, v in payload.items() if k != AUX}


def with_shared_aux(strategy: Strategy, average: str = "mean") -> Strategy:
    def upload(client, server):
        return {**strategy.upload(client, server), AUX: client.agent.aux.variables}

    def aggregate(server, payloads, weights):
        server, global_payload = strategy.aggregate(server, _without_aux(payloads), weights)
        return server, {**global_payload, AUX: average_network(payloads[AUX], weights, average)}

    def commit(server, global_payload, payloads):
        server, out = strategy.commit(server, _without_aux(global_payload), _without_aux(payloads))
        return server, {**out, AUX: global_payload[AUX]}

    def download(client, global_payload, server):
        client = strategy.download(client, _without_aux(global_payload), server)
        aux = client.agent.aux.replace(variables=global_payload[AUX])
        return client.replace(agent=client.agent.replace(aux=aux))

    after_download = None
    if strategy.after_download is not None:
        after_download = lambda client, global_payload, server: strategy.after_download(
            client, _without_aux(global_payload), server)

    return strategy._replace(upload=upload, aggregate=aggregate, commit=commit, download=download,
                             after_download=after_download, doc={**strategy.doc, "aux_model": "aggregated with "
                                                                 "the global model, pruned by ST [paper]"})
