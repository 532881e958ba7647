from csaot_dist.cli import app

app()
