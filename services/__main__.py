from daslam.cli import app

app(prog_name="daslam")
