from aligner_cli.main import run

run()
