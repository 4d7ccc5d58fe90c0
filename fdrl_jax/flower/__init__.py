"""fdrl_jax's federated round for a deployment in which every client is its own process: the client's and
the server's parts (`roles`), what their messages hold (`exchange`, `codec`), and the Flower ClientApp and
ServerApp that carry them (`apps`, which needs the flower extra). README: "Deploying with Flower"."""
