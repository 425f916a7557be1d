"""Report VLM-1 results: a JSON-serialisable summary, text/Markdown tables and PNG figures (paper Tables
3-8, Figs. 3-15). matplotlib is imported only inside the figure functions."""

from .figures import case_figures as case_figures
from .figures import convergence_figures as convergence_figures
from .figures import loads_figure as loads_figure
from .figures import propellant_figure as propellant_figure
from .figures import trajectory_figures as trajectory_figures
from .json_io import REQUIRED_KEYS as REQUIRED_KEYS
from .json_io import load_histories as load_histories
from .json_io import read_json as read_json
from .json_io import summarize as summarize
from .json_io import write_json as write_json
from .tables import PAPER as PAPER
from .tables import case_report as case_report
from .tables import combined_table as combined_table
from .tables import format_table as format_table
from .tables import loads_table as loads_table
from .tables import markdown_table as markdown_table
from .tables import mass_table as mass_table
from .tables import orbit_table as orbit_table
from .tables import solver_table as solver_table
